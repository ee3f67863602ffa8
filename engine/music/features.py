"""Music features (log-mel, onset strength, beats) and motion beats, all from in-memory arrays."""

from __future__ import annotations

from dataclasses import dataclass

import librosa
import numpy as np

from ..config import RATES, Rates

# Bumped whenever a change alters stored features (beats, onsets, mel); part of the library fingerprint.
FEATURES_VERSION = 3

# Log-mel values are decibels of mel power of float audio in [-1, 1], clamped to this range.
DB_MIN = -100.0
DB_MAX = 40.0


def mel_filterbank(rates: Rates = RATES) -> np.ndarray:
    """(n_mels, 1 + n_fft // 2) float32: librosa.filters.mel's Slaney-normalised triangles, the same numbers
    (tests/engine/music/test_features.py compares them), computed here so that serving never imports
    librosa.filters, and scipy.signal and scipy.stats with it (about a second of every start)."""
    fftfreqs = np.fft.rfftfreq(n=rates.n_fft, d=1.0 / rates.sample_rate)
    mel_f = librosa.mel_frequencies(rates.n_mels + 2, fmin=rates.fmin, fmax=rates.fmax)
    fdiff = np.diff(mel_f)
    ramps = np.subtract.outer(mel_f, fftfreqs)
    weights = np.zeros((rates.n_mels, fftfreqs.shape[0]), np.float32)
    for i in range(rates.n_mels):
        weights[i] = np.maximum(0, np.minimum(-ramps[i] / fdiff[i], ramps[i + 2] / fdiff[i + 1]))
    weights *= (2.0 / (mel_f[2: rates.n_mels + 2] - mel_f[: rates.n_mels]))[:, np.newaxis]
    return weights


class LogMel:
    """Log-mel spectrogram at exactly ``rates.mel_fps`` frames/s.

    Frame k is the STFT window centred on sample ``k * mel_hop`` with zeros before the first
    and after the last sample, so a stream cut into any blocks gives the same frames as the
    whole signal (see :meth:`frames_for`).
    """

    def __init__(self, rates: Rates = RATES) -> None:
        self.rates = rates
        self.fb = mel_filterbank(rates)
        self.window = np.hanning(rates.n_fft + 1)[:-1].astype(np.float32)

    def n_frames(self, n_samples: int) -> int:
        """Frames whose centre lies inside a signal of n_samples: ceil(n / hop)."""
        return -(-n_samples // self.rates.mel_hop)

    def frames_for(self, padded: np.ndarray) -> np.ndarray:
        """Mel dB frames of an already padded signal; frame i is centred on ``padded[n_fft//2 + i*hop]``.

        padded: (N,) float32. Returns (F, n_mels) float32 with F = (N - n_fft) // hop + 1.
        """
        r = self.rates
        if padded.shape[0] < r.n_fft:
            return np.zeros((0, r.n_mels), np.float32)
        frames = np.lib.stride_tricks.sliding_window_view(padded, r.n_fft)[:: r.mel_hop]
        spec = np.fft.rfft(frames * self.window, axis=1)
        power = (spec.real**2 + spec.imag**2).astype(np.float32)
        mel = power @ self.fb.T
        db = 10.0 * np.log10(np.maximum(mel, 1e-10))
        return np.clip(db, DB_MIN, DB_MAX).astype(np.float32)

    def offline(self, y: np.ndarray) -> np.ndarray:
        """(N,) mono float audio at rates.sample_rate -> (ceil(N/hop), n_mels) float32 dB."""
        y = np.nan_to_num(np.asarray(y, dtype=np.float32))
        half = self.rates.n_fft // 2
        n = self.n_frames(y.shape[0])
        need = (n - 1) * self.rates.mel_hop + self.rates.n_fft
        padded = np.zeros(max(need, self.rates.n_fft), np.float32)
        padded[half: half + y.shape[0]] = y
        return self.frames_for(padded)[:n]


def onset_strength(mel_db: np.ndarray, rates: Rates = RATES) -> np.ndarray:
    """(F, n_mels) dB -> (F,) onset strength (spectral flux, librosa's definition) at mel rate.

    The frames are centred (see LogMel), so an onset first shows up ``n_fft // (2 * mel_hop)``
    frames early, when it enters the window's leading edge; librosa's ``center=True`` delays the
    envelope by exactly that much, which puts beats on the onsets rather than 2 frames before them.
    """
    if mel_db.shape[0] == 0:
        return np.zeros(0, np.float32)
    env = librosa.onset.onset_strength(S=mel_db.T, lag=1, max_size=1, center=True,
                                       n_fft=rates.n_fft, hop_length=rates.mel_hop)
    return env.astype(np.float32)[: mel_db.shape[0]]


def music_beats(onset: np.ndarray, rates: Rates = RATES, start_bpm: float = 120.0,
                bpm: float | None = None) -> tuple[float, np.ndarray]:
    """librosa beat tracking on an onset envelope at mel rate.

    Returns (tempo in BPM, beat times in seconds). Silence gives (0.0, empty). librosa's own edge
    trimming (``trim=True``) dropped the last 20 s of beats of some loud songs here, so beats are
    tracked untrimmed and only leading/trailing beats with little onset under them (below a quarter
    of the median beat's onset strength, e.g. in silence before the music starts) are removed.
    ``bpm``: a tempo known already (librosa then skips its tempo estimate, most of the cost).
    """
    if onset.shape[0] < 2 or not np.any(onset > 0):
        return 0.0, np.zeros(0)
    tempo, frames = librosa.beat.beat_track(onset_envelope=onset, sr=rates.sample_rate,
                                            hop_length=rates.mel_hop, start_bpm=start_bpm, units="frames",
                                            trim=False, bpm=bpm)
    frames = np.asarray(frames, dtype=np.int64)
    if frames.size:
        lo, hi = np.maximum(frames - 2, 0), np.minimum(frames + 3, onset.shape[0])
        strength = np.array([onset[a:b].max() for a, b in zip(lo, hi, strict=True)])
        strong = np.flatnonzero(strength >= 0.25 * np.median(strength))
        frames = frames[strong[0]: strong[-1] + 1] if strong.size else frames[:0]
    return float(np.atleast_1d(tempo)[0]), frames.astype(np.float64) / rates.mel_fps


@dataclass(frozen=True)
class MotionBeatConfig:
    """Motion beats are local minima of mean joint speed (the paper's definition, via find_peaks)."""

    smooth_sigma_frames: float = 1.0  # Gaussian smoothing of the speed curve before peak picking
    min_distance_s: float = 0.2  # two beats at least this far apart
    prominence: float = 0.02  # m/s: a minimum must dip at least this much below its surroundings


def joint_speed(world: np.ndarray, fps: float) -> np.ndarray:
    """Mean joint speed per frame. world: (T, J, 3) metres. Returns (T,) m/s.

    Central differences (one-sided at the ends), so the speed of frame t is measured around t,
    not over [t-1, t]: a backward difference would put every speed minimum half a frame late.
    """
    if world.shape[0] < 2:
        return np.zeros(world.shape[0])
    return np.linalg.norm(np.gradient(np.asarray(world, dtype=np.float64), axis=0), axis=2).mean(axis=1) * fps


def batch_speed(world: np.ndarray, fps: float) -> np.ndarray:
    """``joint_speed`` of many windows at once: (N, T, J, 3) metres -> (N, T) m/s (float32)."""
    w = np.asarray(world, dtype=np.float32)
    return (np.linalg.norm(np.gradient(w, axis=1), axis=3).mean(axis=2) * fps).astype(np.float32)


def motion_beats(world: np.ndarray, fps: float, cfg: MotionBeatConfig = MotionBeatConfig()) -> np.ndarray:
    """Frame indices of motion beats: local minima of the (smoothed) mean joint speed.

    world: (T, J, 3) metres, y up, root included. Returns (B,) int64 sorted frame indices.
    """
    speed = joint_speed(world, fps)
    if speed.shape[0] < 3:
        return np.zeros(0, np.int64)
    if cfg.smooth_sigma_frames > 0:
        from scipy.ndimage import gaussian_filter1d  # imported here, as find_peaks: a server never needs them

        speed = gaussian_filter1d(speed, cfg.smooth_sigma_frames, mode="nearest")
    from scipy.signal import find_peaks

    peaks, _ = find_peaks(-speed, distance=max(1, int(round(cfg.min_distance_s * fps))),
                          prominence=cfg.prominence)
    return peaks.astype(np.int64)
