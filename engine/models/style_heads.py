"""The music's style heads: ballroom or street (the family), then which ballroom genre, from s_m and style features."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import CheckpointError
from ..music.style_features import FEATURE_NAMES
from .checkpoint import checked_config

if TYPE_CHECKING:
    import torch

HEADS_FORMAT = "choreograph-style-heads"
HEADS_VERSION = 1
REFIT = "refit it (choreograph train-style)"
BALLROOM_GENRES = ("waltz", "rumba", "cha-cha", "tango")
"""The genre head's classes (the ballroom family's genres, engine.choreography.styles.FAMILIES)."""


def style_digest(module: torch.nn.Module) -> str:
    """A short hash of a model's parameters: the heads read its outputs, so they name the S_m they were fit on."""
    return state_digest(module.state_dict())


def state_digest(state: Mapping[str, Any]) -> str:
    """style_digest of a state dict (tensors or numpy arrays: the same hash)."""
    h = hashlib.sha256()
    for k, v in sorted(state.items()):
        h.update(k.encode())
        h.update(np.ascontiguousarray(np.asarray(v), np.float32).tobytes())
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class StyleHeads:
    """Two logistic heads over z = (x - mean) / std, x = (s_m (S,), style features (FEATURE_NAMES)):

    - family: logit of street against ballroom = z . family_w + family_b (> 0: street);
    - genre: log p(genre | ballroom) = log softmax(genre_w z + genre_b) over ``genres``.

    mean, std (D,); family_w (D,); family_b float; genre_w (G, D); genre_b (G,). ``s_m_digest``: style_digest of
    the S_m whose outputs it was fit on; ``meta``: what it was trained on."""

    genres: tuple[str, ...]
    mean: np.ndarray
    std: np.ndarray
    family_w: np.ndarray
    family_b: float
    genre_w: np.ndarray
    genre_b: np.ndarray
    s_m_digest: str = ""
    features: tuple[str, ...] = FEATURE_NAMES
    meta: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        d, g = self.mean.shape[0], len(self.genres)
        if (self.std.shape != (d,) or self.family_w.shape != (d,) or self.genre_w.shape != (g, d)
                or self.genre_b.shape != (g,) or d <= len(self.features)):
            raise CheckpointError(f"style heads: shapes {self.mean.shape} {self.std.shape} {self.family_w.shape} "
                                  f"{self.genre_w.shape} {self.genre_b.shape} do not fit {g} genres")
        if unknown := set(self.genres) - set(BALLROOM_GENRES):
            raise CheckpointError(f"style heads: unknown genres {sorted(unknown)}")

    @property
    def s_m_dims(self) -> int:
        return int(self.mean.shape[0]) - len(self.features)

    def _z(self, s_m: np.ndarray, feats: np.ndarray) -> np.ndarray:
        x = np.concatenate([np.asarray(s_m, np.float64).reshape(-1, self.s_m_dims),
                            np.asarray(feats, np.float64).reshape(-1, len(self.features))], axis=1)
        return (x - self.mean) / self.std

    def family_logit(self, s_m: np.ndarray, feats: np.ndarray) -> np.ndarray:
        """(n, S) s_m and (n, F) features -> (n,) logit of street against ballroom."""
        return self._z(s_m, feats) @ self.family_w + self.family_b

    def genre_log_proba(self, s_m: np.ndarray, feats: np.ndarray) -> np.ndarray:
        """(n, S) s_m and (n, F) features -> (n, G) log p(genre | ballroom), columns ``genres``."""
        s = self._z(s_m, feats) @ self.genre_w.T + self.genre_b
        s = s - s.max(axis=1, keepdims=True)
        return s - np.log(np.exp(s).sum(axis=1, keepdims=True))

    def to_checkpoint(self) -> dict[str, Any]:
        """Format version, config and plain tensors (torch.save; load with weights_only=True)."""
        import torch

        t = {k: torch.from_numpy(np.ascontiguousarray(np.atleast_1d(getattr(self, k)), np.float32))
             for k in _KEYS}
        return {"format": HEADS_FORMAT, "version": HEADS_VERSION,
                "config": {"genres": list(self.genres), "features": list(self.features), "s_m_dims": self.s_m_dims,
                           "s_m_digest": self.s_m_digest},
                "tensors": t, "meta": dict(self.meta or {})}

    @staticmethod
    def from_checkpoint(ck: dict[str, Any], where: str = "style heads checkpoint") -> StyleHeads:
        """CheckpointError unless it is a style-heads checkpoint of this version for these features (strict); its
        tensors may be torch tensors or numpy arrays (an inference export, stream.storage.inference_io)."""
        cfg = checked_config(ck, HEADS_FORMAT, HEADS_VERSION, "style-heads", where, REFIT)
        feats = tuple(cfg.get("features", ()))
        if feats != FEATURE_NAMES:
            raise CheckpointError(f"{where}: fit on features {list(feats)}, this build computes {list(FEATURE_NAMES)};"
                                  f" {REFIT}")
        t = ck.get("tensors") or {}
        if set(t) != set(_KEYS):
            raise CheckpointError(f"{where}: tensors {sorted(t)}, expected {sorted(_KEYS)}")
        try:
            a = {k: np.asarray(t[k], np.float64) for k in _KEYS}
        except (AttributeError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{where}: tensors are not tensors ({exc})") from exc
        if not all(np.isfinite(v).all() for v in a.values()) or (a["std"] <= 0).any():
            raise CheckpointError(f"{where}: non-finite weights or a std <= 0")
        return StyleHeads(tuple(str(g) for g in cfg.get("genres", ())), a["mean"], a["std"], a["family_w"],
                          float(a["family_b"][0]), a["genre_w"], a["genre_b"], str(cfg.get("s_m_digest", "")),
                          feats, dict(ck.get("meta") or {}))


_KEYS = ("mean", "std", "family_w", "family_b", "genre_w", "genre_b")
