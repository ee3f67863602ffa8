"""Evaluation: dance metrics, character metrics, the variants table and the held-out check of the learned modules."""
