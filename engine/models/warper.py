"""The Random Time-Warper D: shift some motion beats slightly and re-interpolate the frames between."""

from __future__ import annotations

import numpy as np


def piecewise_time_map(n_frames: int, src_anchors: np.ndarray, dst_anchors: np.ndarray) -> np.ndarray:
    """Source time (fractional frame) for every output frame, linear between matched anchors.

    src_anchors, dst_anchors: increasing (A,) frame positions that include 0 and n_frames-1.
    """
    return np.interp(np.arange(n_frames, dtype=np.float64), dst_anchors, src_anchors)


def sample_frames(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear interpolation of x (T, ...) at fractional frame times t (T',) -> (T', ...)."""
    t = np.clip(t, 0, x.shape[0] - 1)
    i0 = np.floor(t).astype(np.int64)
    i1 = np.minimum(i0 + 1, x.shape[0] - 1)
    w = (t - i0).reshape((-1,) + (1,) * (x.ndim - 1))
    return x[i0] * (1 - w) + x[i1] * w


def random_time_map(n: int, beats: np.ndarray, rng: np.random.Generator, p_shift: float = 0.6,
                    max_shift: float = 0.35) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random monotonic time map for n frames that moves randomly chosen beats.

    Each chosen beat moves by up to ``max_shift`` of the gap to its neighbouring anchor, so the
    order of anchors never changes. Returns (t (n,) source frame time for every output frame,
    src_beats (B,) the beats that were moved, dst_beats (B,) their new fractional positions).
    """
    b = np.unique(beats[(beats > 0) & (beats < n - 1)]).astype(np.float64)
    src = np.concatenate([[0.0], b, [n - 1.0]])
    dst = src.copy()
    moved = []
    for i in range(1, len(src) - 1):
        if rng.random() >= p_shift:
            continue
        lo = dst[i - 1] + 1.0
        hi = src[i + 1] - 1.0
        gap_l, gap_r = src[i] - lo, hi - src[i]
        if gap_l <= 0 and gap_r <= 0:
            continue
        dst[i] = src[i] + rng.uniform(-max_shift * max(gap_l, 0.0), max_shift * max(gap_r, 0.0))
        moved.append(i)
    idx = np.array(moved, dtype=np.int64)
    return piecewise_time_map(n, src, dst), src[idx], dst[idx]


def random_time_warp(x: np.ndarray, beats: np.ndarray, rng: np.random.Generator, p_shift: float = 0.6,
                     max_shift: float = 0.35) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Warp motion x (T, J, 3) so that randomly chosen beats move in time; the content is kept.

    Returns (warped (T, J, 3), src_beats, dst_beats); ``warped`` at dst_beats equals x at src_beats.
    """
    t, src, dst = random_time_map(x.shape[0], beats, rng, p_shift, max_shift)
    return sample_frames(x, t), src, dst


def beat_curve(beats: np.ndarray, n: int, sigma: float = 3.0) -> np.ndarray:
    """(n,) sum of unit Gaussian bumps (sigma frames) at the given (fractional) beat frames."""
    f = np.arange(n, dtype=np.float64)[:, None]
    b = np.asarray(beats, np.float64)[None, :]
    return np.exp(-0.5 * ((f - b) / sigma) ** 2).sum(axis=1) if b.size else np.zeros(n)
