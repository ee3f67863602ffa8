"""Avatar-side programs that subscribe to a ChoreoGraph Live pose stream."""
