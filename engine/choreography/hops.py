"""Audio blocks of any size in, exact 1-second hops out, timed by sample counts (never the wall clock)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import soxr

from ..config import RATES, Rates
from ..errors import InputError

log = logging.getLogger(__name__)

SILENCE_RMS = 1e-4
"""A hop whose level (see ``Hop.level``) is below this (-80 dBFS) counts as silent."""

MIN_RATE = 8_000
MAX_RATE = 192_000
MAX_CHANNELS = 8
SAMPLE_LIMIT = 16.0
"""Samples are clamped to +-16 (+24 dBFS): anything louder is garbage, and would overflow the mel's float32 power."""


def check_format(sample_rate: int, channels: int, what: str = "audio") -> None:
    """InputError unless ``sample_rate`` is 8..192 kHz and ``channels`` 1..8 (``what`` names the file or stream)."""
    if not MIN_RATE <= sample_rate <= MAX_RATE:
        raise InputError(f"{what}: unsupported sample rate {sample_rate} Hz (use {MIN_RATE // 1000} to "
                         f"{MAX_RATE // 1000} kHz)")
    if not 1 <= channels <= MAX_CHANNELS:
        raise InputError(f"{what}: unsupported channel count {channels} (use 1 to {MAX_CHANNELS})")


@dataclass(frozen=True)
class Hop:
    """One hop of mono audio at the engine rate: samples [start, start + n) of the stream.

    Every hop holds exactly ``rates.hop_samples`` samples except the stream's last (``last``), which
    holds what was left (possibly none), and the first when its scheduler was given a shorter one.
    """

    index: int
    start: int
    samples: np.ndarray  # (n,) float32
    sample_rate: int
    last: bool = False
    dc: float | None = None  # the DC already there before this hop (the previous hop's mean), if known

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
    def mean(self) -> float:
        return float(np.mean(self.samples, dtype=np.float64)) if self.n else 0.0

    @property
    def level(self) -> float:
        """RMS, or the RMS about the DC already there (``dc``: the previous hop's mean) when that is lower.

        A steady DC offset is not sound (the log-mel, from 30 Hz, never sees it), but a change of DC is: a
        hop of constant 0.1 after silence is heard (a click), the next such hop is silent."""
        rms = self.rms
        if self.dc is None or not self.n:
            return rms
        ac = float(np.sqrt(np.mean(np.square(self.samples - np.float32(self.dc), dtype=np.float64))))
        return min(rms, ac)

    @property
    def silent(self) -> bool:
        return self.level < SILENCE_RMS


class HopScheduler:
    """Cuts a stream of mono blocks into hops of exactly ``rates.hop_samples`` samples.

    ``feed`` returns the hops that became complete; ``finish`` returns the last, partial hop.
    The result depends only on the concatenated samples, never on how they were split.
    ``first``: the length of the first hop (1..hop_samples; default a whole hop), so that the hops end at
    ``first + k * hop_samples`` (see ``engine_first_hop``).
    """

    def __init__(self, rates: Rates = RATES, first: int | None = None) -> None:
        self.rates = rates
        self.hop_samples = rates.hop_samples
        self.first = rates.hop_samples if first is None else int(first)
        if not 1 <= self.first <= self.hop_samples:
            raise ValueError(f"the first hop must hold 1..{self.hop_samples} samples, got {first}")
        self._pending: list[np.ndarray] = []
        self._n_pending = 0
        self._next_start = 0
        self._index = 0
        self._dc: float | None = None  # the previous hop's mean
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
        if self._n_pending < self._need():
            return []
        buf = np.concatenate(self._pending)
        hops = []
        off = 0
        while buf.shape[0] - off >= (need := self._need()):
            hops.append(self._make(buf[off: off + need].copy(), last=False))
            off += need
        rest = buf[off:]
        self._pending = [rest] if rest.shape[0] else []
        self._n_pending = rest.shape[0]
        return hops

    def _need(self) -> int:
        return self.first if self._index == 0 else self.hop_samples

    def finish(self) -> Hop:
        """The final hop: the samples left over (fewer than a hop, maybe none), marked ``last``."""
        if self.finished:
            raise InputError("the stream was already finished")
        rest = np.concatenate(self._pending) if self._pending else np.zeros(0, np.float32)
        self._pending, self._n_pending = [], 0
        self.finished = True
        return self._make(rest, last=True)

    def _make(self, samples: np.ndarray, last: bool) -> Hop:
        own = float(np.mean(samples, dtype=np.float64)) if samples.shape[0] else 0.0
        # the first hop has no history: its own mean stands for the DC that was there
        hop = Hop(self._index, self._next_start, samples, self.rates.sample_rate, last,
                  own if self._dc is None else self._dc)
        self._dc = own
        self._index += 1
        self._next_start += samples.shape[0]
        return hop


def engine_first_hop(latency_s: float, lead_s: float, rates: Rates = RATES) -> int:
    """The first hop's length (samples) for an engine that chooses the node for second t ``lead_s`` before
    audio up to t + ``latency_s`` has arrived: hops then end at t + latency_s - lead_s (mod one hop)."""
    n = rates.hop_samples
    first = int(round((latency_s - lead_s) * rates.sample_rate)) % n
    return first or n


class AudioConverter:
    """Any rate and channel count -> mono float32 at the engine rate, block by block (streaming soxr).

    ``convert`` may hold back a few samples inside the resampler; ``flush`` returns them at the end. The
    output depends only on the concatenated input, never on how it was split, and equals soxr's one-shot
    resampling of the whole (so a file decoded in blocks is bit-identical to one decoded at once).

    Bad samples are repaired, counted and logged once per converter (one stream or one file): NaN/Inf
    become 0 (``nonfinite``), finite samples beyond +-``SAMPLE_LIMIT`` are clamped (``clamped``). Both are
    repaired per channel, before the channels are mixed, so one broken channel does not silence the rest.
    Hard clipping at +-1 and DC offsets pass through unchanged (see ``Hop.level`` for silence).
    """

    def __init__(self, sample_rate: int, channels: int, rates: Rates = RATES, name: str = "",
                 out_rate: int | None = None) -> None:
        self.name = name or "audio stream"
        check_format(sample_rate, channels, self.name)
        self.sample_rate = sample_rate
        self.channels = channels
        self.out_rate = out_rate or rates.sample_rate
        self.nonfinite = 0
        self.clamped = 0
        self.samples_in = 0
        self._rs = (soxr.ResampleStream(sample_rate, self.out_rate, 1, dtype="float32", quality="HQ")
                    if sample_rate != self.out_rate else None)

    def convert(self, block: np.ndarray) -> np.ndarray:
        """(n,) or (n, channels) samples -> (m,) mono float32 at the engine rate."""
        a = np.asarray(block, dtype=np.float32)
        if a.ndim == 1 and self.channels == 1:
            a = a[:, None]
        if a.ndim != 2 or a.shape[1] != self.channels:
            raise InputError(f"{self.name}: audio block of shape {a.shape} for {self.channels} channel(s)")
        a = self._repair(a)
        mono = a.mean(axis=1) if self.channels > 1 else a[:, 0]
        self.samples_in += a.shape[0]
        if self._rs is None:
            return np.ascontiguousarray(mono)
        return np.asarray(self._rs.resample_chunk(np.ascontiguousarray(mono), last=False), np.float32)

    def flush(self) -> np.ndarray:
        """The samples still inside the resampler (call once, at the end of the stream)."""
        if self._rs is None:
            return np.zeros(0, np.float32)
        return np.asarray(self._rs.resample_chunk(np.zeros(0, np.float32), last=True), np.float32)

    def _repair(self, a: np.ndarray) -> np.ndarray:
        bad = ~np.isfinite(a)
        n_bad = int(np.count_nonzero(bad))
        if n_bad:
            if not self.nonfinite:
                log.warning("%s: NaN/Inf samples replaced by 0 (from %.2f s; counted, not logged again)",
                            self.name, self.samples_in / self.sample_rate)
            self.nonfinite += n_bad
            a = np.where(bad, np.float32(0.0), a)
        loud = np.abs(a) > SAMPLE_LIMIT
        n_loud = int(np.count_nonzero(loud))
        if n_loud:
            if not self.clamped:
                log.warning("%s: samples beyond +-%g clamped (from %.2f s; counted, not logged again)",
                            self.name, SAMPLE_LIMIT, self.samples_in / self.sample_rate)
            self.clamped += n_loud
            a = np.clip(a, -SAMPLE_LIMIT, SAMPLE_LIMIT)
        return a
