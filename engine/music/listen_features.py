"""What the listener measures: causal, gain-free features of the log-mel, one vector per listener frame."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import RATES, Rates
from .listencore import CONTENT, mean_db, vector

FEATURE_NAMES = (
    # level against the running noise floor (never restarted: they carry the quiet itself)
    "excess",  # mean dB of the last 0.5 s above the noise floor, over the bands (0 for a steady hiss)
    "full",  # share of the bands 10 dB above the noise floor over the last 0.5 s
    # content, over the current sound (windows restart where it starts; NaN while too short)
    "evar",  # std of the 0.1-s energy (dB) over the last 2 s (a steady noise barely varies)
    "gap05",  # share of the last 0.5 s's frames 6 dB below its mean power (syllable gaps)
    "gap1",  # the same over the last second
    "gap2",  # share of the last 2 s's frames 10 dB below its mean power (pauses)
    "gap4",  # the same over the last 4 s (phrase pauses)
    "deep",  # share of the last 2 s's frames 20 dB below its mean power (speech falls silent, music rarely)
    "midgap",  # gap1 of the 300-4000 Hz band alone (the voice's band dips between syllables)
    "flux05",  # mean onset (positive log-mel difference, dB per frame) over the last 0.5 s
    "flux",  # the same over the last second
    "pulse2",  # the onsets' normalised autocorrelation peak at beat lags (0.3-1 s) over the last 2 s
    "pulse",  # the same over the last 3 s
    "pulse4",  # the same over the last 4 s
    "prep",  # the 3-s autocorrelation at twice the peak's lag (a beat repeats, a syllable rhythm does not)
    "lowgap",  # share of the last second's frames 10 dB below the mean power below 150 Hz (a bass holds)
    "specstab",  # mean |dB| change of the band-mean-free spectrum between the last two 0.5-s halves (timbre holds)
    "low",  # energy below 150 Hz relative to all energy, dB, over the last second (kick and bass)
    "high",  # energy above 4 kHz relative to all energy, dB, over the last second (fricatives, hi-hats)
    "censd",  # std of the spectral centroid (octaves) over the last second (voiced/unvoiced alternation)
    "hfsd",  # std of the high share (dB) over the last second (fricatives come and go)
    "hold05",  # share of the spectral peaks below 1 kHz still there 0.1 s later, over the last 0.5 s (held notes)
    "hold",  # the same over the last second
    "glide",  # share of those peaks found one band off 0.1 s later instead (a voice's pitch glides)
    "hold3",  # share of the last second's peaks below 1 kHz held in the same band for 0.3 s (a note, not a vowel)
    "recur",  # share of the last 0.5 s's peaks in bands that held peaks over the 1.5 s before (the harmony holds)
    "renew",  # share of the last 0.5 s's peaks held 0.3 s in bands mostly empty over the 1.5 s before (new notes;
    # a hum's never are)
)
N_FEATURES = len(FEATURE_NAMES)
if FEATURE_NAMES[2:] != CONTENT:  # the kernel's order: the two level features, then the content features
    raise ImportError("listen features: FEATURE_NAMES and listencore.CONTENT disagree")


@dataclass(frozen=True)
class ListenFeatureConfig:
    """Windows of the listener's features, in mel frames (60/s at the default rates)."""

    frame_hop: int = 6  # mel frames per listener frame (10 listener frames per second)
    history: int = 240  # mel frames kept (the longest window)
    floor_block: int = 30  # the noise floor is the quietest block (per band) of ...
    floor_blocks: int = 10  # ... the last this many blocks (5 s); a block of held, changing notes (music: ...
    floor_hold: float = 0.15  # ... at least this share of its peaks held 0.3 s, and ...
    floor_renew: float = 0.02  # ... at least this share of them new notes) never raises the floor: held strings are
    # not a room's sound (between the training bank's medians of hold3, 0.02-0.04 in speech and rooms and 0.32 in
    # music, and of renew, 0 in a hum)
    steady_run: int = 10  # after this many listener frames whose levels lie within ...
    steady_db: float = 6.0  # ... this many dB of each other, a frame ...
    jump_db: float = 10.0  # ... this many dB above them starts a new sound: the content windows restart there;
    drop_run: int = 5  # so do this many steady listener frames ...
    drop_db: float = 15.0  # ... this many dB below the steady_run frames before them (a sound that stopped)
    # a sound that rises over frames which leave the steady stretch restarts nothing (letting it, tried in 9c1f72b,
    # cost a song's idle windows at latency 0; README "Music, speech and quiet")
    low_hz: float = 150.0
    high_hz: float = 4000.0
    mid_hz: tuple[float, float] = (300.0, 4000.0)
    peak_hz: float = 1000.0  # spectral peaks are looked for below this (where the bands resolve harmonics) ...
    peak_db: float = 25.0  # ... within this many dB of the frame's highest band there
    peak_lag: int = 6  # mel frames between the spectra compared for held peaks
    onset_max_hz: float = 6000.0  # the beat tracker's onset bands


# window in mel frames at 60 fps, shortest (restarted) window it is defined on
_W = {"evar": (120, 30), "gap05": (30, 15), "gap1": (60, 30), "gap2": (120, 60), "gap4": (240, 120),
      "deep": (120, 60), "midgap": (60, 30), "flux05": (30, 15), "flux": (60, 30), "pulse2": (120, 90),
      "pulse": (180, 120), "pulse4": (240, 180), "prep": (180, 150), "lowgap": (60, 30), "specstab": (60, 36),
      "low": (60, 30), "high": (60, 30), "censd": (60, 30), "hfsd": (60, 30), "hold05": (30, 18),
      "hold": (60, 30), "glide": (60, 30), "hold3": (60, 36), "recur": (120, 90),
      "renew": (120, 90)}
_RECUR_LAST = 30  # mel frames of recur's recent part (0.5 s at 60 fps)


def ready_s(name: str, rates: Rates = RATES) -> float:
    """Seconds of a sound before content feature ``name`` is defined (0 for the level features)."""
    return _W[name][1] / 60.0 if name in _W else 0.0


class ListenFeatures:
    """Feed log-mel frames (any block sizes); get one feature vector per ``frame_hop`` frames.

    Causal and split-invariant, to the bit: frames are processed ``frame_hop`` at a time whatever blocks they
    come in, so the vectors after frames [0, n) do not depend on how they were fed. Every feature is a difference
    or ratio of levels, so a gain change of the input changes none of them (except around the moment it happens).
    The content features look at the current sound only: a level jump after a steady stretch (a song after a
    pause or a room's hiss, a voice after silence) or a steady drop well below what played (a sound that stopped)
    restarts their windows, so a song is judged on the song alone; a content feature whose window is not yet
    long enough is NaN (the model leaves it out)."""

    def __init__(self, rates: Rates = RATES, cfg: ListenFeatureConfig = ListenFeatureConfig()) -> None:
        import librosa

        self.rates, self.cfg = rates, cfg
        if cfg.floor_block % cfg.frame_hop or cfg.history < 4 * rates.mel_fps:
            raise ValueError("listen features: floor_block must be a multiple of frame_hop, history >= 4 s")
        freqs = librosa.mel_frequencies(rates.n_mels + 2, fmin=rates.fmin, fmax=rates.fmax)[1:-1]
        self._low = freqs < cfg.low_hz
        self._high = freqs > cfg.high_hz
        self._mid = (freqs > cfg.mid_hz[0]) & (freqs < cfg.mid_hz[1])
        self._npk = max(int(np.sum(freqs < cfg.peak_hz)), 3)
        self._onset = freqs < cfg.onset_max_hz
        self._logf = np.log2(freqs)
        scale = rates.mel_fps / 60.0
        self._w = {k: (max(int(round(a * scale)), 2), max(int(round(b * scale)), 2)) for k, (a, b) in _W.items()}
        self._wins = np.array([self._w[k] for k in CONTENT], np.int64)  # the kernel's windows, CONTENT's order
        self._no_floor = np.zeros(rates.n_mels)
        self._cap = 2 * cfg.history + 2 * cfg.frame_hop
        self._recur_last = max(int(round(_RECUR_LAST * scale)), 2)
        self.reset()

    def reset(self) -> None:
        n, c = self.rates.n_mels, self._cap
        self._pow = np.zeros((c, n), np.float64)  # the mel frames as power
        # per frame: energy dB, onset, centroid, low share dB, high share dB, mid dB, low dB, energy power,
        # peaks, peaks held, peaks one band off, peaks held over three lags
        self._q = np.zeros((c, 12), np.float64)
        self._pk = np.zeros((c, self._npk - 2), bool)
        self._hk = np.zeros((c, self._npk - 2), bool)  # the peaks held over three lags (0.3 s)
        self._len = 0  # frames in the buffers
        self._pending = np.zeros((0, n), np.float64)  # frames of an unfinished listener frame
        self._prev: np.ndarray | None = None
        self._n = 0  # mel frames processed
        self._block = np.zeros(n)  # running power sum of the current floor block
        self._blocks: list[np.ndarray] = []  # dB means of the last floor blocks
        self._floor: np.ndarray | None = None  # their per-band minimum (the noise floor)
        self._seg = 0  # mel frame the content windows start at
        self._levels: list[float] = []  # dB of the last listener frames (for the restarts)

    @property
    def n_frames(self) -> int:
        """Mel frames fed so far."""
        return self._n + self._pending.shape[0]

    def feed(self, mel: np.ndarray) -> np.ndarray:
        """(f, n_mels) dB frames following the ones fed before -> (k, N_FEATURES) new feature vectors."""
        mel = np.nan_to_num(np.asarray(mel, np.float64).reshape(-1, self.rates.n_mels), nan=-100.0,
                            posinf=100.0, neginf=-100.0)
        mel = np.concatenate([self._pending, np.clip(mel, -200.0, 200.0)])
        hop, fb = self.cfg.frame_hop, self.cfg.floor_block
        k = mel.shape[0] // hop
        out = np.empty((k, N_FEATURES))
        batch = max(1, (self._cap - self.cfg.history) // hop)  # listener frames whose mel frames go in at once
        i = 0
        while i < k:
            b = min(k - i, batch)
            start = self._push(mel[i * hop: (i + b) * hop])
            for r in range(b):
                end = start + (r + 1) * hop
                self._advance(end - hop, end)
                if self._n % fb == 0:
                    blk = 10.0 * np.log10(self._block / fb + 1e-12)
                    if self._floor is not None and self._tonal(end):
                        blk = np.minimum(blk, self._floor)
                    self._blocks.append(blk)
                    del self._blocks[: -self.cfg.floor_blocks]
                    self._floor = np.min(np.stack(self._blocks), axis=0)
                    self._block = np.zeros_like(self._block)
                out[i + r] = self._vector(end)
            i += b
        self._pending = mel[k * hop:].copy()
        return out

    def _push(self, m: np.ndarray) -> int:
        """Per-frame quantities of mel frames ``m`` (f, n_mels) into the buffers; returns the index of the first."""
        cfg, f = self.cfg, m.shape[0]
        if self._len + f > self._cap:
            keep = cfg.history
            self._pow[:keep] = self._pow[self._len - keep: self._len]
            self._q[:keep] = self._q[self._len - keep: self._len]
            self._pk[:keep] = self._pk[self._len - keep: self._len]
            self._hk[:keep] = self._hk[self._len - keep: self._len]
            self._len = keep
        p = np.power(10.0, m / 10.0)
        tot = p.sum(axis=1) + 1e-12
        prev = np.vstack([(self._prev if self._prev is not None else m[0])[None], m[:-1]])
        d = np.maximum(m - prev, 0.0)
        j = self._len
        q = self._q[j: j + f]
        q[:, 0] = 10.0 * np.log10(tot)
        q[:, 1] = d[:, self._onset].mean(axis=1)
        q[:, 2] = (p * self._logf).sum(axis=1) / tot
        low = 10.0 * np.log10(p[:, self._low].sum(axis=1) + 1e-12)
        q[:, 3] = low - q[:, 0]
        q[:, 4] = 10.0 * np.log10(p[:, self._high].sum(axis=1) + 1e-12) - q[:, 0]
        q[:, 5] = 10.0 * np.log10(p[:, self._mid].sum(axis=1) + 1e-12)
        q[:, 6] = low
        q[:, 7] = tot
        lo = m[:, : self._npk]
        pk = (lo[:, 1:-1] > lo[:, :-2]) & (lo[:, 1:-1] >= lo[:, 2:]) \
            & (lo[:, 1:-1] > lo.max(axis=1, keepdims=True) - cfg.peak_db)
        self._pk[j: j + f] = pk
        q[:, 8] = pk.sum(axis=1)
        lag = cfg.peak_lag
        near = pk.copy()
        near[:, 1:] |= pk[:, :-1]
        near[:, :-1] |= pk[:, 1:]
        q[:, 9:12] = 0.0
        a = max(lag - j, 0)  # the first frames of a stream have no frame lag before them
        if a < f:
            before = self._pk[j + a - lag: j + f - lag]
            q[a:, 9] = (before & pk[a:]).sum(axis=1)
            q[a:, 10] = (before & near[a:] & ~pk[a:]).sum(axis=1)
        a = max(3 * lag - j, 0)
        self._hk[j: j + f] = False
        if a < f:
            held = pk[a:].copy()
            for r in (1, 2, 3):
                held &= self._pk[j + a - r * lag: j + f - r * lag]
            q[a:, 11] = held.sum(axis=1)
            self._hk[j + a: j + f] = held
        self._pow[j: j + f] = p
        self._len += f
        self._prev = m[-1].copy()
        return j

    def _tonal(self, end: int) -> bool:
        """Whether the floor block ending at buffered mel frame ``end`` holds changing notes (music, not a room): its
        peaks held 0.3 s (hold3) and new ones among them (renew, against the 1.5 s before)."""
        cfg, fb = self.cfg, self.cfg.floor_block
        a, before = end - fb, 3 * fb
        if a < before:
            return False
        peaks = float(self._q[a:end, 8].sum())
        if peaks <= 0 or float(self._q[a:end, 11].sum()) < cfg.floor_hold * peaks:
            return False
        occ = _add(self._pk[a - before: a], 0) / before
        return int(np.count_nonzero(self._hk[a:end][:, occ < 0.5])) >= cfg.floor_renew * peaks

    def _advance(self, a: int, b: int) -> None:
        """One listener frame, the buffered mel frames [a, b): the floor block's sum and the restarts."""
        cfg, f = self.cfg, b - a
        self._block += self._pow[a:b].sum(axis=0)
        self._n += f
        # a jump above a steady stretch, or a steady drop well below what played, starts a new sound
        lv = self._levels
        lv.append(10.0 * math.log10(float(self._q[a:b, 7].mean())))
        run, drop = cfg.steady_run, cfg.drop_run
        if len(lv) > run:
            ref = lv[-run - 1: -1]
            if max(ref) - min(ref) < cfg.steady_db and lv[-1] > max(ref) + cfg.jump_db:
                self._seg = self._n - f
        if len(lv) >= run + drop:
            now, ref = lv[-drop:], lv[-run - drop: -drop]
            if max(now) - min(now) < cfg.steady_db and ref[-1] > max(now) + cfg.steady_db \
                    and max(now) < mean_db(np.array(ref)) - cfg.drop_db:
                self._seg = max(self._seg, self._n - drop * f)
        del lv[: -(run + drop)]

    def _vector(self, n: int) -> np.ndarray:
        """The feature vector at buffered mel frame ``n`` (a listener frame boundary)."""
        v = np.empty(N_FEATURES)
        floor = self._floor
        vector(self._q, self._pow, self._pk, self._hk, floor if floor is not None else self._no_floor,
               floor is not None, n, self._n - self._seg, self._wins, self.rates.mel_fps, self.cfg.peak_lag,
               self._recur_last, v)
        return v


_add = np.add.reduce  # a sum without np.mean's and np.sum's call overhead (the same numbers)
