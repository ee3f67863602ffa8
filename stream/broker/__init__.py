"""Broker mode: the engine's link to NATS, the subjects and hello records, and the relay that fans rooms out."""
