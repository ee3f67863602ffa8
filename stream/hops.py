"""Audio blocks of any size in, exact 1-second hops out, timed by sample counts (never the wall clock)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import soxr

from engine.config import RATES, Rates
from engine.errors import InputError

SILENCE_RMS = 1e-4
"""A hop whose RMS is below this (-80 dBFS) counts as silent."""


@dataclass(frozen=True)
class Hop:
    """One hop of mono audio at the engine rate: samples [start, start + n) of the stream.

    Every hop holds exactly ``rates.hop_samples`` samples except the stream's last (``last``), which
    holds what was left (possibly none).
    """

    index: int
    start: int
    samples: np.ndarray  # (n,) float32
    sample_rate: int
    last: bool = False

    @property
    def n(self) -> int:
        return int(self.samples.shape[0])

    @property
    def end(self) -> int:
        return self.start + self.n

    @property
    def t0(self) -> float:
        """Music time of the first sample, seconds."""
        return self.start / self.sample_rate

    @property
    def t1(self) -> float:
        """Music time just after the last sample, seconds."""
        return self.end / self.sample_rate

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(np.square(self.samples, dtype=np.float64)))) if self.n else 0.0

    @property
    def silent(self) -> bool:
        return self.rms < SILENCE_RMS


class HopScheduler:
    """Cuts a stream of mono blocks into hops of exactly ``rates.hop_samples`` samples.

    ``feed`` returns the hops that became complete; ``finish`` returns the last, partial hop.
    The result depends only on the concatenated samples, never on how they were split.
    """

    def __init__(self, rates: Rates = RATES) -> None:
        self.rates = rates
        self.hop_samples = rates.hop_samples
        self._pending: list[np.ndarray] = []
        self._n_pending = 0
        self._next_start = 0
        self._index = 0
        self.finished = False

    @property
    def samples(self) -> int:
        """Samples received so far."""
        return self._next_start + self._n_pending

    def feed(self, block: np.ndarray) -> list[Hop]:
        """(n,) mono float32 samples -> the hops they completed (often none)."""
        if self.finished:
            raise InputError("audio fed after the end of the stream")
        b = np.asarray(block, dtype=np.float32).reshape(-1)
        if b.shape[0] == 0:
            return []
        self._pending.append(b)
        self._n_pending += b.shape[0]
        if self._n_pending < self.hop_samples:
            return []
        buf = np.concatenate(self._pending)
        hops = []
        off = 0
        while buf.shape[0] - off >= self.hop_samples:
            hops.append(self._make(buf[off: off + self.hop_samples].copy(), last=False))
            off += self.hop_samples
        rest = buf[off:]
        self._pending = [rest] if rest.shape[0] else []
        self._n_pending = rest.shape[0]
        return hops

    def finish(self) -> Hop:
        """The final hop: the samples left over (fewer than a hop, maybe none), marked ``last``."""
        if self.finished:
            raise InputError("the stream was already finished")
        rest = np.concatenate(self._pending) if self._pending else np.zeros(0, np.float32)
        self._pending, self._n_pending = [], 0
        self.finished = True
        return self._make(rest, last=True)

    def _make(self, samples: np.ndarray, last: bool) -> Hop:
        hop = Hop(self._index, self._next_start, samples, self.rates.sample_rate, last)
        self._index += 1
        self._next_start += samples.shape[0]
        return hop


class AudioConverter:
    """Any rate and channel count -> mono float32 at the engine rate, block by block (streaming soxr).

    ``convert`` may hold back a few samples inside the resampler; ``flush`` returns them at the end.
    """

    def __init__(self, sample_rate: int, channels: int, rates: Rates = RATES) -> None:
        if sample_rate <= 0 or channels <= 0:
            raise InputError(f"unusable audio format: {sample_rate} Hz, {channels} channels")
        self.sample_rate = sample_rate
        self.channels = channels
        self.out_rate = rates.sample_rate
        self._rs = (soxr.ResampleStream(sample_rate, self.out_rate, 1, dtype="float32", quality="HQ")
                    if sample_rate != self.out_rate else None)

    def convert(self, block: np.ndarray) -> np.ndarray:
        """(n,) or (n, channels) samples -> (m,) mono float32 at the engine rate."""
        a = np.asarray(block, dtype=np.float32)
        if a.ndim == 2:
            if a.shape[1] != self.channels:
                raise InputError(f"audio block has {a.shape[1]} channels, expected {self.channels}")
            a = a.mean(axis=1) if self.channels > 1 else a[:, 0]
        elif a.ndim != 1 or self.channels != 1:
            raise InputError(f"audio block of shape {a.shape} for {self.channels} channels")
        a = np.nan_to_num(a, nan=0.0, posinf=0.0, neginf=0.0)
        if self._rs is None:
            return np.ascontiguousarray(a)
        return np.asarray(self._rs.resample_chunk(np.ascontiguousarray(a), last=False), np.float32)

    def flush(self) -> np.ndarray:
        """The samples still inside the resampler (call once, at the end of the stream)."""
        if self._rs is None:
            return np.zeros(0, np.float32)
        return np.asarray(self._rs.resample_chunk(np.zeros(0, np.float32), last=True), np.float32)
