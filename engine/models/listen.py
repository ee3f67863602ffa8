"""The listener's classifier: music, speech or quiet from the listen features (logistic heads by window length)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cached_property
from typing import Any

import numpy as np

from ..errors import CheckpointError
from ..music.listen_features import FEATURE_NAMES, ListenFeatureConfig
from .checkpoint import checked_config

LISTENER_FORMAT = "choreograph-listener"
LISTENER_VERSION = 3  # 3: the config records the features' settings (engine.music.listen_features)
CLASSES = ("music", "speech", "quiet")
"""What the listener hears, in the order of the model's outputs."""
MUSIC, SPEECH, QUIET = range(3)
RETRAIN = "retrain it (choreograph train-listener)"


@dataclass(frozen=True)
class ListenerHead:
    """p(class | features) = softmax(W h + b) over the features named ``columns``, z standardised by the training
    mean and std, h = z (logistic) or h = tanh(W1 z + b1) (one hidden layer): mean, std (F,); weight (3, H);
    bias (3,); w1 (H, F) and b1 (H,), or both None."""

    columns: tuple[str, ...]
    mean: np.ndarray
    std: np.ndarray
    weight: np.ndarray
    bias: np.ndarray
    w1: np.ndarray | None = None
    b1: np.ndarray | None = None

    @property
    def hidden(self) -> int:
        """Hidden units (0: logistic)."""
        return 0 if self.w1 is None else int(self.w1.shape[0])

    def __post_init__(self) -> None:
        f = len(self.columns)
        h = self.hidden or f
        if (self.w1 is None) != (self.b1 is None) or (self.w1 is not None and self.b1 is not None and (
                self.w1.shape != (h, f) or self.b1.shape != (h,))):
            raise CheckpointError(f"listener head: hidden layer shapes do not fit {f} features")
        if self.mean.shape != (f,) or self.std.shape != (f,) or self.weight.shape != (len(CLASSES), h) \
                or self.bias.shape != (len(CLASSES),):
            raise CheckpointError(f"listener head: shapes {self.mean.shape} {self.std.shape} {self.weight.shape} "
                                  f"{self.bias.shape} do not fit {f} features and {len(CLASSES)} classes")
        if unknown := set(self.columns) - set(FEATURE_NAMES):
            raise CheckpointError(f"listener head: unknown features {sorted(unknown)}")

    @cached_property
    def _cols(self) -> list[int]:
        """The head's columns' indices in a FEATURE_NAMES vector."""
        return [FEATURE_NAMES.index(c) for c in self.columns]

    def scores(self, x: np.ndarray) -> np.ndarray:
        """(n, N_FEATURES) -> (n, 3) logits."""
        z = (np.asarray(x, np.float64)[:, self._cols] - self.mean) / self.std
        if self.w1 is not None and self.b1 is not None:
            z = np.tanh(z @ self.w1.T + self.b1)
        return z @ self.weight.T + self.bias


@dataclass(frozen=True)
class ListenerModel:
    """Heads from the shortest windows to the longest: a frame is judged by the last head whose features are all
    defined (the content features are NaN until the current sound has lasted long enough for their window), a
    frame no head can judge is uniform. features: the names the vectors carry, in order (checked against
    engine.music.listen_features.FEATURE_NAMES at load); meta: what it was trained on."""

    heads: tuple[ListenerHead, ...]
    features: tuple[str, ...] = FEATURE_NAMES
    meta: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        if not self.heads:
            raise CheckpointError("listener model: no heads")

    @cached_property
    def _cols(self) -> list[list[int]]:
        """Each head's columns' indices in this model's feature vectors."""
        return [[self.features.index(c) for c in h.columns] for h in self.heads]

    def log_proba(self, x: np.ndarray) -> np.ndarray:
        """(n, N_FEATURES) features -> (n, 3) log p(class | features) (music, speech, quiet)."""
        x = np.asarray(x, np.float64).reshape(-1, len(self.features))
        s = np.zeros((x.shape[0], len(CLASSES)))
        fin = np.isfinite(x)
        for h, cols in zip(self.heads, self._cols, strict=True):
            ok = fin[:, cols].all(axis=1)
            if ok.any():
                s[ok] = h.scores(np.where(fin[ok], x[ok], 0.0))
        s = s - s.max(axis=-1, keepdims=True)
        return s - np.log(np.exp(s).sum(axis=-1, keepdims=True))

    def to_checkpoint(self) -> dict[str, Any]:
        """Format version, config and plain tensors (torch.save; load with weights_only=True)."""
        import torch

        t = {f"{i}.{k}": torch.from_numpy(np.ascontiguousarray(getattr(h, k), np.float32))
             for i, h in enumerate(self.heads) for k in _keys(h.hidden)}
        return {"format": LISTENER_FORMAT, "version": LISTENER_VERSION,
                "config": {"features": list(self.features), "feature_config": feature_config(),
                           "classes": list(CLASSES),
                           "heads": [{"columns": list(h.columns), "hidden": h.hidden} for h in self.heads]},
                "tensors": t, "meta": dict(self.meta or {})}

    @staticmethod
    def from_checkpoint(ck: dict[str, Any], where: str = "listener checkpoint") -> ListenerModel:
        """CheckpointError unless it is a listener checkpoint of this version for these features (strict); its
        tensors may be torch tensors or numpy arrays (an inference export, stream.storage.inference_io)."""
        cfg = checked_config(ck, LISTENER_FORMAT, LISTENER_VERSION, "listener", where, RETRAIN)
        feats = tuple(cfg.get("features", ()))
        if feats != FEATURE_NAMES or tuple(cfg.get("classes", ())) != CLASSES:
            raise CheckpointError(f"{where}: trained on features {list(feats)}, this build computes "
                                  f"{list(FEATURE_NAMES)}; {RETRAIN}")
        got = cfg.get("feature_config")
        if _plain(got) != feature_config():
            was: dict[str, Any] = got if isinstance(got, dict) else {}
            diff = {k: (was.get(k), v) for k, v in feature_config().items() if _plain(was.get(k)) != v}
            raise CheckpointError(f"{where}: its features were computed with other settings (trained, now: {diff}); "
                                  f"{RETRAIN}")
        heads_cfg = cfg.get("heads")
        if not isinstance(heads_cfg, list) or not heads_cfg:
            raise CheckpointError(f"{where}: no heads")
        if not all(isinstance(h, dict) and isinstance(h.get("columns"), list) and isinstance(h.get("hidden"), int)
                   for h in heads_cfg):
            raise CheckpointError(f"{where}: heads must name their columns and hidden units")
        t = ck.get("tensors") or {}
        keys = {f"{i}.{k}" for i, h in enumerate(heads_cfg) for k in _keys(h["hidden"])}
        if set(t) != keys:
            raise CheckpointError(f"{where}: tensors {sorted(t)}, expected {sorted(keys)}")
        try:
            arrays = {k: np.asarray(t[k], np.float64) for k in keys}
        except (AttributeError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{where}: tensors are not tensors ({exc})") from exc
        if not all(np.isfinite(a).all() for a in arrays.values()) \
                or any((arrays[f"{i}.std"] <= 0).any() for i in range(len(heads_cfg))):
            raise CheckpointError(f"{where}: non-finite weights or a std <= 0")
        heads = tuple(ListenerHead(tuple(str(c) for c in h["columns"]),
                                   **{k: arrays[f"{i}.{k}"] for k in _keys(h["hidden"])})
                      for i, h in enumerate(heads_cfg))
        return ListenerModel(heads, feats, dict(ck.get("meta") or {}))


def _keys(hidden: int) -> tuple[str, ...]:
    return ("mean", "std", "weight", "bias") + (("w1", "b1") if hidden else ())


def feature_config() -> dict[str, Any]:
    """This build's listen-feature settings as a checkpoint records them (tuples as lists, as JSON has them)."""
    return {k: _plain(v) for k, v in asdict(ListenFeatureConfig()).items()}


def _plain(v: Any) -> Any:
    """Tuples as lists, all the way down (a torch checkpoint and a JSON export give the same value)."""
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v
