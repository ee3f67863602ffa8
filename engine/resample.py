"""Resampling of motion to the canonical frame rate (interpolation, never frame dropping)."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from .errors import InputError


def resampled_length(n_frames: int, src_fps: float, dst_fps: float) -> int:
    """Number of output frames covering the same span: frames at k/dst_fps <= (n-1)/src_fps."""
    if n_frames < 1:
        return 0
    duration = (n_frames - 1) / src_fps
    return int(np.floor(duration * dst_fps + 1e-9)) + 1


def resample_motion(x: np.ndarray, src_fps: float, dst_fps: float) -> np.ndarray:
    """Resample a motion array along axis 0 from ``src_fps`` to ``dst_fps``.

    x: (T, ...) positions (e.g. (T, J, 3) metres). Frame k of the output is the motion at time
    k / dst_fps, by cubic-spline interpolation of the source (which is exact for motion that is
    locally cubic and avoids the aliasing of frame dropping). Downsampling by a large factor first
    low-passes with a moving average of the decimation width, so fast jitter does not alias.
    Returns (T', ...) float64.
    """
    if src_fps <= 0 or dst_fps <= 0:
        raise InputError(f"frame rates must be positive (got {src_fps} -> {dst_fps})")
    x = np.asarray(x, dtype=np.float64)
    if x.shape[0] < 2:
        raise InputError(f"need at least 2 frames to resample, got {x.shape[0]}")
    if src_fps == dst_fps:
        return x.copy()
    ratio = src_fps / dst_fps
    if ratio > 2.0:
        # anti-alias: box filter about one output frame wide (odd width), edges replicated
        w = int(round(ratio)) | 1
        pad = w // 2
        xp = np.concatenate([np.repeat(x[:1], pad, 0), x, np.repeat(x[-1:], pad, 0)], axis=0)
        c = np.cumsum(xp, axis=0)
        c = np.concatenate([np.zeros_like(c[:1]), c], axis=0)
        x = (c[w:] - c[:-w]) / w
    t_src = np.arange(x.shape[0]) / src_fps
    n_out = resampled_length(x.shape[0], src_fps, dst_fps)
    t_dst = np.arange(n_out) / dst_fps
    return np.asarray(CubicSpline(t_src, x, axis=0)(t_dst))
