"""Music features: log-mel, onsets and beats offline, the streaming mel and windows, the causal beat tracker."""
