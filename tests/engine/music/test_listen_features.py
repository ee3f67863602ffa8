"""The listen features' restarts: a level jump after a steady stretch restarts the content windows at the jump."""

from __future__ import annotations

import numpy as np

from engine.config import RATES
from engine.music.listen_features import FEATURE_NAMES, ListenFeatureConfig, ListenFeatures

HOP = ListenFeatureConfig().frame_hop  # mel frames per listener frame
READY = 5  # listener frames of a sound before evar is defined (0.5 s)


def _mel(rise: list[float], rng: np.random.Generator) -> np.ndarray:
    """3 s of a steady hum (log-mel within 1 dB), then listener frames ``rise`` dB above it, then a sound 25 dB
    above it that varies as a voice does; (n, n_mels) dB."""
    base = -70.0 + rng.uniform(-0.5, 0.5, (30 * HOP, 1))
    ramp = np.repeat(np.asarray(rise, float), HOP).reshape(-1, 1) - 70.0
    voice = -45.0 + rng.uniform(-8.0, 8.0, (40 * HOP, 1))
    return np.vstack([base, ramp, voice]) + rng.uniform(-0.2, 0.2, (1, RATES.n_mels))


def _evar(mel: np.ndarray) -> np.ndarray:
    """The listener frames' evar (its window restarts with the sound; NaN for its first 0.5 s)."""
    x = ListenFeatures(RATES).feed(mel.astype(np.float32))
    return x[:, FEATURE_NAMES.index("evar")]


def test_a_jump_after_a_steady_stretch_restarts_the_windows_there() -> None:
    """The voice is judged on the voice alone: from the jump, evar waits its 0.5 s, then is defined throughout."""
    ev = _evar(_mel([], np.random.default_rng(0)))
    jump = 30
    assert np.isfinite(ev[jump - 1]) and np.isnan(ev[jump: jump + READY - 1]).all(), ev[28: 40]
    assert np.isfinite(ev[jump + READY - 1:]).all(), ev[28: 40]


def test_a_rise_within_the_steady_stretch_is_part_of_it() -> None:
    """A frame that rises less than steady_db over the stretch keeps it steady: the windows restart at the jump."""
    rng = np.random.default_rng(1)
    for rise in ([0.3, 0.0], [4.0]):
        ev = _evar(_mel(rise, rng))
        jump = 30 + len(rise)
        assert np.isfinite(ev[jump - 1]) and np.isnan(ev[jump: jump + READY - 1]).all() \
            and np.isfinite(ev[jump + READY - 1]), (rise, ev[28: 40])
