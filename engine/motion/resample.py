"""Resampling of motion to the canonical frame rate (interpolation, never frame dropping)."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import fftconvolve, firwin

from ..errors import InputError


def resampled_length(n_frames: int, src_fps: float, dst_fps: float) -> int:
    """Number of output frames covering the same span: frames at k/dst_fps <= (n-1)/src_fps."""
    if n_frames < 1:
        return 0
    duration = (n_frames - 1) / src_fps
    return int(np.floor(duration * dst_fps + 1e-9)) + 1


def lowpass_motion(x: np.ndarray, src_fps: float, cutoff_hz: float) -> np.ndarray:
    """Zero-phase low-pass along axis 0: a Kaiser-windowed sinc FIR (about 80 dB stop band, pass band
    flat to 3e-4 up to ``0.75 * cutoff_hz``), the ends extended by point reflection so constant and
    linear motion pass through exactly, up to the very first and last frames."""
    half = int(np.ceil(5.0 * src_fps / cutoff_hz))  # transition band about cutoff / 2 wide
    taps = firwin(2 * half + 1, cutoff_hz, window=("kaiser", 8.0), fs=src_fps)
    pad = [(half, half)] + [(0, 0)] * (x.ndim - 1)
    xp = np.pad(x, pad, mode="reflect", reflect_type="odd")
    return np.asarray(fftconvolve(xp, taps.reshape((-1,) + (1,) * (x.ndim - 1)), mode="valid", axes=0))


def resample_motion(x: np.ndarray, src_fps: float, dst_fps: float) -> np.ndarray:
    """Resample a motion array along axis 0 from ``src_fps`` to ``dst_fps``.

    x: (T, ...) positions (e.g. (T, J, 3) metres). Frame k of the output is the motion at time
    k / dst_fps, by cubic-spline interpolation of the source (which is exact for motion that is
    locally cubic and avoids the aliasing of frame dropping). Downsampling by more than 2x first
    low-passes at 0.8 x the output Nyquist rate (see :func:`lowpass_motion`), so fast jitter does
    not alias while the dance band keeps its amplitude. Returns (T', ...) float64.
    """
    if src_fps <= 0 or dst_fps <= 0:
        raise InputError(f"frame rates must be positive (got {src_fps} -> {dst_fps})")
    x = np.asarray(x, dtype=np.float64)
    if x.shape[0] < 2:
        raise InputError(f"need at least 2 frames to resample, got {x.shape[0]}")
    if src_fps == dst_fps:
        return x.copy()
    if src_fps / dst_fps > 2.0:
        x = lowpass_motion(x, src_fps, 0.4 * dst_fps)
    t_src = np.arange(x.shape[0]) / src_fps
    n_out = resampled_length(x.shape[0], src_fps, dst_fps)
    t_dst = np.arange(n_out) / dst_fps
    return np.asarray(CubicSpline(t_src, x, axis=0)(t_dst))
