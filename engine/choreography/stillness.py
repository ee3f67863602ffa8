"""The node cost's stillness term: a node that barely moves while the music plays costs, as a dancer would not stand."""

from __future__ import annotations

import numpy as np

from .clipindex import ClipIndex


def slow_speeds(index: ClipIndex, quantile: float) -> np.ndarray:
    """(C,) float32 per clip: the ``quantile`` of its family's per-second speeds as recorded (ClipIndex.second_speed
    over every clip of the family; clips without a family share one reference). Real dancers of the family move
    slower than this ``quantile`` of the time (5 %, the default: 0.20 m/s ballroom, 0.32 m/s street in the default
    library; 10 %: 0.30 and 0.45)."""
    fam = np.array([f or "" for f in index.family])
    out = np.zeros(index.n_clips, np.float32)
    if index.n_clips == 0 or index.second_speed.size == 0:
        return out
    for f in np.unique(fam):
        m = fam == f
        out[m] = float(np.quantile(index.second_speed[m], quantile))
    return out


def node_speed(index: ClipIndex, clips: np.ndarray, pos: np.ndarray, a: int, fps: int = 20) -> np.ndarray:
    """(K,) mean joint speed (m/s, root-relative) that node a of a segment's candidates plays: each output frame's
    source step at its recorded speed (ClipIndex.frame_speed) times the warp's rate there. clips (K,), pos (K, 4 *
    fps) the segment's fractional source frames (0..F-1) per output frame."""
    lo = a * fps
    p = pos[:, max(lo - 1, 0): lo + fps]  # (K, fps + 1); (K, fps) for the segment's first node
    step = np.abs(np.diff(p, axis=1))
    src = np.clip(np.rint(p[:, 1:]).astype(np.int64), 1, index.clip_len - 1)  # a clip's own steps only
    return (index.frame_speed[index.clip_first[clips][:, None] + src] * step).mean(axis=1)


def stillness(speed: np.ndarray, slow: np.ndarray) -> np.ndarray:
    """(n,) in [0, 1]: 1 - speed / slow where a node moves slower than its family's slow speed, else 0; speed (n,)
    m/s (``node_speed``), slow (n,) m/s (``slow_speeds``; 0: no term)."""
    s = np.asarray(slow, np.float64)
    ratio = np.divide(np.asarray(speed, np.float64), s, out=np.ones_like(s), where=s > 0)
    return np.clip(1.0 - ratio, 0.0, 1.0)
