"""Training code for the learned modules (kept apart from the model definitions)."""
