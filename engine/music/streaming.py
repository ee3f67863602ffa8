"""Incremental music analysis: streaming log-mel (identical to the offline one), 4-s windows, the tracked beats."""

from __future__ import annotations

import logging

import numpy as np

from ..config import RATES, Rates
from .beattrack import BeatCue, BeatTrackConfig, BeatTracker, window_cue
from .features import LogMel

log = logging.getLogger(__name__)


class StreamingMel:
    """Feed audio blocks of any size; get the log-mel frames that became complete.

    Frame k is centred on sample k * hop with zeros before the stream start and (after
    ``finish``) after its end, so the concatenated output equals ``LogMel.offline`` of the whole.
    """

    def __init__(self, rates: Rates = RATES, logmel: LogMel | None = None) -> None:
        self.rates = rates
        self.logmel = logmel or LogMel(rates)
        self._buf = np.zeros(rates.n_fft // 2, np.float32)  # left zero padding
        self._samples = 0
        self._frames = 0

    @property
    def samples(self) -> int:
        return self._samples

    def feed(self, block: np.ndarray) -> np.ndarray:
        """(n,) float32 mono -> (f, n_mels) new frames."""
        block = np.nan_to_num(np.asarray(block, np.float32).reshape(-1), nan=0.0, posinf=0.0, neginf=0.0)
        self._buf = np.concatenate([self._buf, block])
        self._samples += block.shape[0]
        return self._drain()

    def finish(self) -> np.ndarray:
        """Pad the end with zeros and return the last frames (those centred inside the signal)."""
        total = self.logmel.n_frames(self._samples)
        self._buf = np.concatenate([self._buf, np.zeros(self.rates.n_fft, np.float32)])
        out = self._drain()
        return out[: max(0, total - (self._frames - out.shape[0]))]

    def _drain(self) -> np.ndarray:
        r = self.rates
        n = (self._buf.shape[0] - r.n_fft) // r.mel_hop + 1 if self._buf.shape[0] >= r.n_fft else 0
        if n <= 0:
            return np.zeros((0, r.n_mels), np.float32)
        frames = self.logmel.frames_for(self._buf[: (n - 1) * r.mel_hop + r.n_fft])
        self._buf = self._buf[n * r.mel_hop:]
        self._frames += n
        return frames


class MelWindows:
    """Accumulated mel frames and the 4-s windows m^t = frames [60 t, 60 t + 240).

    At the end of the music (``close``) a window that runs past the last frame is completed by
    mirroring the music backwards ('symmetric' padding), which keeps its tempo; music shorter
    than one window is padded the same way (and logged).
    """

    def __init__(self, rates: Rates = RATES) -> None:
        self.rates = rates
        self._chunks: list[np.ndarray] = []
        self._mel = np.zeros((0, rates.n_mels), np.float32)
        self.closed = False

    def extend(self, frames: np.ndarray) -> None:
        if frames.shape[0]:
            self._chunks.append(frames)

    def close(self) -> None:
        self.closed = True

    @property
    def mel(self) -> np.ndarray:
        if self._chunks:
            self._mel = np.concatenate([self._mel, *self._chunks])
            self._chunks = []
        return self._mel

    @property
    def n_frames(self) -> int:
        return self._mel.shape[0] + sum(c.shape[0] for c in self._chunks)

    def ready(self, t: int) -> bool:
        """Whether m^t can be formed now."""
        end = (t * self.rates.hop_seconds + self.rates.window_seconds) * self.rates.mel_fps
        return self.n_frames >= end or (self.closed and self.n_frames > 0)

    def window(self, t: int) -> np.ndarray:
        """(240, n_mels) dB window starting at second t (needs ``ready(t)``)."""
        r = self.rates
        start = t * r.hop_seconds * r.mel_fps
        mel = self.mel
        w = mel[start: start + r.window_mel]
        if w.shape[0] == r.window_mel:
            return w
        if not self.closed:
            raise ValueError(f"window {t} is not complete yet")
        return pad_symmetric(mel, start, r.window_mel)


def pad_symmetric(mel: np.ndarray, start: int, length: int) -> np.ndarray:
    """Frames [start, start+length) of mel, continuing past its end by mirroring (repeatedly)."""
    if mel.shape[0] == 0:
        return np.full((length, mel.shape[1]), -100.0, np.float32)
    ext = mel
    while ext.shape[0] < start + length:
        ext = np.concatenate([ext, ext[::-1]])
    return ext[start: start + length]


def beat_period_frames(mel: np.ndarray, rates: Rates = RATES, lookback_s: float = 8.0,
                       default_bpm: float = 120.0) -> float:
    """Beat period in mel frames from the onset autocorrelation of the last ``lookback_s`` seconds
    (librosa's tempo estimator); ``default_bpm`` for silence or too little audio."""
    import librosa

    from .features import onset_strength

    tail = mel[-int(lookback_s * rates.mel_fps):]
    onset = onset_strength(tail) if tail.shape[0] > rates.mel_fps else np.zeros(0)
    bpm = default_bpm
    if onset.shape[0] > rates.mel_fps and float(onset.max()) > 1e-3:
        est = librosa.feature.tempo(onset_envelope=onset, sr=rates.sample_rate, hop_length=rates.mel_hop,
                                    start_bpm=default_bpm, aggregate=np.median)
        if np.isfinite(est).all() and float(est[0]) > 0:
            bpm = float(est[0])
    return 60.0 * rates.mel_fps / bpm


def extrapolate(mel: np.ndarray, n_future: int, period: float) -> np.ndarray:
    """Predict the next n_future mel frames by carrying the beat grid on: the music of a whole
    number of beat periods earlier (at least n_future frames back, so only real frames are copied).
    With too little music for that, the music so far is mirrored instead."""
    if n_future <= 0:
        return np.zeros((0, mel.shape[1]), np.float32)
    if mel.shape[0] == 0:
        return np.full((n_future, mel.shape[1]), -100.0, np.float32)
    lag = int(round(max(1, int(np.ceil(n_future / period))) * period))
    if lag > mel.shape[0]:
        return pad_symmetric(mel, mel.shape[0], n_future)
    start = mel.shape[0] - lag
    return mel[start: start + n_future]


def window_with_prediction(wins: MelWindows, t: int, period: float | None = None) -> tuple[np.ndarray, int]:
    """m^t from the frames received so far, the missing future predicted by ``extrapolate``.

    Returns (window (240, n_mels), number of predicted frames). With the whole window received (or
    the music closed) it is exactly ``wins.window(t)`` and nothing is predicted.
    """
    r = wins.rates
    start = t * r.hop_seconds * r.mel_fps
    end = start + r.window_mel
    mel = wins.mel
    if mel.shape[0] >= end or wins.closed:
        return wins.window(t), 0
    p = period if period is not None else beat_period_frames(mel, r)
    fut = extrapolate(mel, end - mel.shape[0], p)
    if start >= mel.shape[0]:
        win = fut[start - mel.shape[0]:]
    else:
        win = np.concatenate([mel[start:], fut])
    return win[: r.window_mel], end - max(mel.shape[0], start)


def node_music_beats(cue: BeatCue, t: int, rates: Rates = RATES, total: int | None = None) -> np.ndarray:
    """Music beat times (seconds from the start of second t, in [0, 1)) for the node of second t: the beats
    of its window's ``BeatCue`` (``engine.music.beattrack.window_cue``) within the window's first second, and only
    on real music (before ``total`` mel frames when the music has ended)."""
    fps = rates.hop_seconds * rates.mel_fps
    start = t * fps
    stop = start + fps if total is None else min(start + fps, total)
    b = np.asarray(cue.beats, np.float64)
    return (b[(b >= start) & (b < stop)] - start) / rates.mel_fps


class MusicTracker:
    """The causal beat tracker fed from the music as the engine needs it, the same way offline and live.

    For the window m^t it has heard the mel frames up to the window's end or up to what has arrived,
    whichever is first (so at full latency exactly the window, as offline, whatever was received past
    it), and gives the window's ``BeatCue``. Frames are taken from a ``MelWindows`` whose frame 0 is
    absolute frame ``base_frames`` (a live stream drops old mel)."""

    def __init__(self, rates: Rates = RATES, cfg: BeatTrackConfig | None = None) -> None:
        self.rates = rates
        self.tracker = BeatTracker(rates, cfg or BeatTrackConfig())

    def reset(self) -> None:
        self.tracker.reset()

    def cue(self, wins: MelWindows, t: int, base_frames: int = 0) -> BeatCue:
        """Feed what window t may hear (``t`` and frames absolute) and return its cue."""
        r = self.rates
        end = (t * r.hop_seconds + r.window_seconds) * r.mel_fps
        heard = base_frames + wins.n_frames
        upto = min(end, heard)
        fed = self.tracker.n_frames
        if upto > fed:
            if fed < base_frames:
                raise RuntimeError(f"the beat tracker is at frame {fed}, but the mel before {base_frames} was dropped")
            self.tracker.feed(wins.mel[fed - base_frames: upto - base_frames])
        total = heard if wins.closed else None
        return window_cue(self.tracker, t, r, total)
