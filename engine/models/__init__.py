"""Model definitions: style embeddings, beat-count head, tempo-density estimators (no training code)."""
