"""Synthetic room sounds and labelled mixes (songs, speech, quiet) for training and testing the listener."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, fftconvolve, lfilter

from ..config import RATES
from ..models.listen import CLASSES

QUIET_KINDS = ("silence", "white", "pink", "brown", "room", "hum", "hvac", "clicks", "applause", "babble")
"""Sounds that are neither music nor speech: a mic's hiss, a room's tone, mains hum, a fan, keyboard clicks,
applause, the murmur of a crowd (``babble`` needs speech to build it from)."""


def rms_db(y: np.ndarray) -> float:
    """RMS level in dBFS (-200 for digital silence)."""
    return 10.0 * float(np.log10(np.mean(np.square(np.asarray(y, np.float64))) + 1e-20))


def at_db(y: np.ndarray, db: float) -> np.ndarray:
    """``y`` scaled to ``db`` dBFS RMS (silence stays silence)."""
    level = rms_db(y)
    if level < -190:
        return np.asarray(y, np.float32)
    return (np.asarray(y, np.float64) * 10.0 ** ((db - level) / 20.0)).astype(np.float32)


def _shaped(n: int, rng: np.random.Generator, tilt: float, corner_hz: float | None, sr: int) -> np.ndarray:
    """Gaussian noise with a 1 / f^tilt power spectrum, low-passed (one pole) above ``corner_hz``."""
    spec = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n, 1.0 / sr)
    f[0] = f[1] if n > 1 else 1.0
    gain = f ** (-tilt / 2.0)
    if corner_hz is not None:
        gain = gain / np.sqrt(1.0 + (f / corner_hz) ** 2)
    return np.fft.irfft(spec * gain, n)


def quiet_sound(kind: str, seconds: float, rng: np.random.Generator, db: float = -60.0,
                speech: np.ndarray | None = None, sr: int = RATES.sample_rate) -> np.ndarray:
    """(n,) float32: ``seconds`` of one of QUIET_KINDS at ``db`` dBFS RMS (``silence``: zeros)."""
    n = int(round(seconds * sr))
    t = np.arange(n) / sr
    if kind == "silence":
        return np.zeros(n, np.float32)
    if kind == "white":
        x = rng.standard_normal(n)
    elif kind == "pink":
        x = _shaped(n, rng, 1.0, None, sr)
    elif kind == "brown":
        x = _shaped(n, rng, 2.0, None, sr)
        x -= fftconvolve(x, np.ones(sr // 10) / (sr // 10), "same")  # no DC drift
    elif kind == "room":
        x = _shaped(n, rng, rng.uniform(0.3, 1.0), rng.uniform(200.0, 1000.0), sr)
    elif kind == "hum":
        f0 = float(rng.choice([50.0, 60.0]))
        x = sum(np.sin(2 * np.pi * f0 * k * t + rng.uniform(0, 2 * np.pi)) / k ** rng.uniform(0.5, 1.5)
                for k in range(1, 9)) + 0.02 * rng.standard_normal(n)
    elif kind == "hvac":
        sway = 1.0 + 0.2 * np.sin(2 * np.pi * rng.uniform(0.1, 0.5) * t)
        x = _shaped(n, rng, 0.0, rng.uniform(80.0, 600.0), sr) * sway
    elif kind == "clicks":  # keys or a mouse: short bursts at irregular times
        x = 0.001 * rng.standard_normal(n)
        burst = int(0.008 * sr)
        at = np.cumsum(rng.exponential(0.35 * sr, int(seconds / 0.35) + 4)).astype(np.int64)
        for p in at[at < n - burst]:
            env = np.exp(-np.arange(burst) / (burst / 6))
            x[p: p + burst] += rng.uniform(0.2, 1.0) * env * rng.standard_normal(burst)
    elif kind == "applause":  # many people clapping, each at their own rate
        x = np.zeros(n)
        burst = int(0.012 * sr)
        for _ in range(30):
            rate = rng.uniform(3.0, 6.0)
            at = np.cumsum(rng.normal(sr / rate, 0.08 * sr / rate, int(seconds * rate) + 3)).astype(np.int64)
            at = at + int(rng.integers(0, sr))
            for p in at[(at > 0) & (at < n - burst)]:
                x[p: p + burst] += rng.uniform(0.5, 1.0) * np.exp(-np.arange(burst) / (burst / 8)) \
                    * rng.standard_normal(burst)
    elif kind == "babble":  # a crowd murmuring: many voices at once, none followable
        if speech is None or speech.shape[0] < sr:
            raise ValueError("babble needs at least a second of speech to build from")
        x = np.zeros(n)
        for _ in range(8):
            shift = int(rng.integers(0, speech.shape[0]))
            x += np.resize(np.roll(speech, shift), n) * rng.uniform(0.5, 1.0)
    else:
        raise ValueError(f"unknown quiet sound {kind!r}; choose one of {', '.join(QUIET_KINDS)}")
    return at_db(np.asarray(x, np.float64), db)


def syllables(y: np.ndarray, sr: int = RATES.sample_rate) -> list[tuple[int, int]]:
    """[start, end) samples of the syllable-sized chunks of speech ``y``: cut at the dips of its 10-ms envelope
    (at least 3 dB below the peaks around them, at least 80 ms apart); near-silent chunks are left out."""
    from scipy.signal import find_peaks

    hop = sr // 100
    n = y.shape[0] // hop
    if n < 8:
        return [(0, y.shape[0])]
    env = 10.0 * np.log10(np.mean(np.square(np.asarray(y[: n * hop], np.float64)).reshape(n, hop), axis=1) + 1e-12)
    env = np.convolve(env, np.ones(3) / 3, "same")
    cuts, _ = find_peaks(-env, distance=8, prominence=3.0)
    edges = np.concatenate([[0], cuts, [n]]) * hop
    top = float(env.max())
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)
            if b - a >= 4 * hop and float(env[a // hop: b // hop].max()) > top - 35.0]


def resplice(y: np.ndarray, rng: np.random.Generator, seconds: float, sr: int = RATES.sample_rate) -> np.ndarray:
    """New speech from the syllables of ``y``: runs of 1-4 consecutive syllables in a random order, joined with
    5-ms fades, with a short pause after some (0.1-0.7 s) and a long one (0.8-1.5 s) now and then; ``seconds`` long."""
    chunks = syllables(y, sr)
    fade = max(int(0.005 * sr), 1)
    ramp = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, fade))
    out: list[np.ndarray] = []
    total, want = 0, int(seconds * sr)
    while total < want:
        i = int(rng.integers(0, len(chunks)))
        run = int(rng.integers(1, 5))
        a, b = chunks[i][0], chunks[min(i + run, len(chunks)) - 1][1]
        c = np.asarray(y[a:b], np.float64).copy()
        if c.shape[0] > 2 * fade:
            c[:fade] *= ramp
            c[-fade:] *= ramp[::-1]
        out.append(c)
        total += c.shape[0]
        u = rng.uniform()
        pause = rng.uniform(0.1, 0.7) if u < 0.25 else rng.uniform(0.8, 1.5) if u < 0.3 else 0.0
        if pause:
            out.append(np.zeros(int(pause * sr)))
            total += out[-1].shape[0]
    return np.concatenate(out)[:want].astype(np.float32)


def vary_speech(y: np.ndarray, rng: np.random.Generator, variant: int, sr: int = RATES.sample_rate,
                seconds: float | None = None) -> np.ndarray:
    """A variant of a speech recording, as a different talker in a different room might say something else:
    the recording itself (variant 0 mod 4), time-reversed (1), or re-spliced from its syllables into new
    sentences (2, 3; ``seconds`` long, default its own length); then read faster or slower and higher or lower
    (resampled), stretched in time without changing pitch, with a second talker under it now and then, through
    a duller, thinner or telephone microphone, in a room with some reverb, compressed or clipped now and then,
    at some level, over a noise floor 10-45 dB below it (the draws come from ``rng``)."""
    import librosa
    import soxr

    y = np.asarray(y, np.float32)
    seconds = seconds or y.shape[0] / sr
    kind = variant % 4
    z = y if kind == 0 else y[::-1].copy() if kind == 1 else resplice(y if rng.uniform() < 0.7 else y[::-1], rng,
                                                                        seconds, sr)
    z = z.astype(np.float32)
    if rng.uniform() < 0.8:
        factor = float(np.exp(rng.uniform(np.log(0.8), np.log(1.25))))
        z = np.asarray(soxr.resample(z, sr, int(sr * factor)), np.float32)
    if rng.uniform() < 0.35:
        z = librosa.effects.time_stretch(z, rate=float(np.exp(rng.uniform(np.log(0.75), np.log(1.35)))))
    x = np.asarray(z, np.float64)
    if rng.uniform() < 0.2:  # a second talker, quieter
        other = resplice(y[::-1] if rng.uniform() < 0.5 else y, rng, x.shape[0] / sr, sr)
        other = soxr.resample(other, sr, int(sr * rng.uniform(0.75, 1.3)))
        x = x + at_db(np.resize(other, x.shape[0]), rms_db(x) - rng.uniform(3.0, 15.0))
    mic = rng.uniform()
    if mic < 0.2:
        b, a = butter(2, rng.uniform(2500, 5000) / (sr / 2))
        x = lfilter(b, a, x)
    elif mic < 0.4:
        b, a = butter(2, rng.uniform(100, 300) / (sr / 2), "high")
        x = lfilter(b, a, x)
    elif mic < 0.5:
        b, a = butter(2, [300 / (sr / 2), 3400 / (sr / 2)], "band")
        x = lfilter(b, a, x)
    if rng.uniform() < 0.5:
        m = int(0.6 * sr)
        ir = rng.standard_normal(m) * np.exp(-np.arange(m) / (sr * rng.uniform(0.03, 0.12)))
        ir[0] = rng.uniform(1.0, 4.0)
        x = fftconvolve(x, ir / np.sqrt(np.sum(ir ** 2)))[: x.shape[0]]
    x = at_db(x, rng.uniform(-45.0, -8.0)).astype(np.float64)
    dyn = rng.uniform()
    if dyn < 0.15:  # shouted into a mic that clips
        x = np.clip(x * 10.0 ** (rng.uniform(10.0, 30.0) / 20.0), -1.0, 1.0)
    elif dyn < 0.3:  # a compressor (soft saturation about the speech's own level)
        level = rms_db(x)
        x = at_db(np.tanh(x / (10.0 ** (level / 20.0) * rng.uniform(0.3, 1.5))), level).astype(np.float64)
    floor = quiet_sound(str(rng.choice(["white", "pink", "room", "hum", "hvac"])), x.shape[0] / sr, rng,
                        rms_db(x) - rng.uniform(10.0, 45.0), sr=sr)
    return np.clip(x + floor[: x.shape[0]], -1.0, 1.0).astype(np.float32)


@dataclass(frozen=True)
class Part:
    """One stretch of a mix: its audio and what it is (a class of engine.models.listen.CLASSES)."""

    audio: np.ndarray  # (n,) float32 mono at the engine rate
    label: str
    name: str = ""


@dataclass(frozen=True)
class Mix:
    """Parts played one after another: audio (N,), and per part its label, name and [start, end) seconds."""

    audio: np.ndarray
    labels: tuple[str, ...]
    names: tuple[str, ...]
    bounds: np.ndarray  # (P, 2) seconds

    def label_at(self, t: np.ndarray) -> np.ndarray:
        """(n,) the label index (CLASSES) of what plays at music times ``t`` seconds."""
        idx = np.searchsorted(self.bounds[:, 1], np.asarray(t, np.float64), side="right")
        idx = np.minimum(idx, len(self.labels) - 1)
        return np.array([CLASSES.index(self.labels[i]) for i in idx], np.int64)


def build_mix(parts: Sequence[Part], sr: int = RATES.sample_rate, floor: np.ndarray | None = None) -> Mix:
    """The parts back to back, with ``floor`` (a room's noise, looped) under all of them when given."""
    audio = np.concatenate([np.asarray(p.audio, np.float32) for p in parts])
    if floor is not None and floor.size:
        audio = audio + np.resize(np.asarray(floor, np.float32), audio.shape[0])
    ends = np.cumsum([p.audio.shape[0] for p in parts]) / sr
    bounds = np.stack([np.concatenate([[0.0], ends[:-1]]), ends], axis=1)
    return Mix(audio.astype(np.float32), tuple(p.label for p in parts), tuple(p.name for p in parts), bounds)


def staccato(y: np.ndarray, rng: np.random.Generator, sr: int = RATES.sample_rate,
             duty: tuple[float, float] = (0.25, 0.5), depth_db: tuple[float, float] = (20.0, 40.0)) -> np.ndarray:
    """Music played staccato: a gate open for the first ``duty`` of every beat (or, 40 % of the time, every half
    beat) that librosa's tracker finds in ``y``, and ``depth_db`` down between, with 5-ms ramps (both drawn from
    their ranges once per call). What a song's sparse bars sound like (stabs on the beat, a percussion break, a
    filtered intro): gaps like speech's, on a beat speech lacks. Music without beats is returned as it is. (n,) mono
    in, (n,) float32 out."""
    import librosa

    x = np.asarray(y, np.float32)
    _, beats = librosa.beat.beat_track(y=x, sr=sr, units="samples")
    beats = np.asarray(beats, np.int64)
    if beats.size < 4:
        return x
    if rng.uniform() < 0.4:  # eighths: the half beats too
        beats = np.sort(np.concatenate([beats, (beats[:-1] + beats[1:]) // 2]))
    duty_, floor = rng.uniform(*duty), 10.0 ** (-rng.uniform(*depth_db) / 20.0)
    gain = np.full(x.shape[0], floor, np.float64)
    ramp = max(int(0.005 * sr), 1)
    for a, b in zip(beats[:-1], beats[1:], strict=True):
        n_open = max(int((b - a) * duty_), 2 * ramp + 1)
        env = np.ones(n_open)
        env[:ramp] = np.linspace(floor, 1.0, ramp)
        env[-ramp:] = np.linspace(1.0, floor, ramp)
        part = gain[a: a + n_open]  # a view: the gate's open stretch, cut at the end of y
        part[:] = np.maximum(part, env[: part.shape[0]])
    return (x * gain).astype(np.float32)
