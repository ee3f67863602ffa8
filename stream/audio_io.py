"""Decoding audio files (wav/ogg/flac/mp3, any rate and channel count) to mono at the engine rate."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import soundfile as sf
import soxr

from engine.config import RATES
from engine.errors import InputError

log = logging.getLogger(__name__)


def to_mono(data: np.ndarray) -> np.ndarray:
    """(N,) or (N, C) -> (N,) float32 mean of channels."""
    data = np.asarray(data, dtype=np.float32)
    return data if data.ndim == 1 else data.mean(axis=1)


def resample_audio(y: np.ndarray, src_rate: int, dst_rate: int = RATES.sample_rate) -> np.ndarray:
    """(N,) float32 at src_rate -> float32 at dst_rate (soxr, high quality)."""
    if src_rate == dst_rate:
        return y.astype(np.float32)
    return np.asarray(soxr.resample(y, src_rate, dst_rate, quality="HQ"), dtype=np.float32)


def load_audio(path: str | Path, sample_rate: int = RATES.sample_rate) -> np.ndarray:
    """Decode a whole audio file to (N,) mono float32 at sample_rate. InputError names the file."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such audio file")
    try:
        data, rate = sf.read(str(p), dtype="float32", always_2d=True)
    except (sf.LibsndfileError, RuntimeError, ValueError) as exc:
        raise InputError(f"{p}: cannot decode audio ({exc})") from exc
    if data.shape[0] == 0:
        raise InputError(f"{p}: audio file holds no samples")
    y = to_mono(data)
    if not np.isfinite(y).all():
        log.warning("%s: NaN/Inf samples replaced by 0", p)
        y = np.nan_to_num(y, nan=0.0, posinf=0.0, neginf=0.0)
    return resample_audio(y, int(rate), sample_rate)
