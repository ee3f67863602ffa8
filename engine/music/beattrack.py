"""Causal beat tracking whose tempo, phase and confidence carry from hop to hop (tempo HMM, cumulative score)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import RATES, Rates
from ..errors import ConfigError
from ..models.warper import beat_curve
from .beatcore import F_EVIDENCE, I_LOCK, I_SINCE, chain_last, feed, offset_now

__all__ = ["BeatCue", "BeatTrackConfig", "BeatTracker", "window_beats", "window_cue"]


@dataclass(frozen=True)
class BeatTrackConfig:
    """Settings of the causal tracker (frame counts are mel frames, 60/s at the default rates).

    The tracker is BTrack's design (Stark, Davies and Plumbley, DAFx 2009), fed per mel frame:

    - onset: mean positive log-mel difference over the bands below ``onset_max_hz`` (hi-hats mark
      subdivisions, not beats: on the two charted songs the bands above 6 kHz peak on the off-beat);
    - tempo: every ``tempo_every`` frames, the autocorrelation of the last ``acf_seconds`` of the
      (adaptively thresholded) onset goes through a comb-filter bank (4 harmonics) over log-spaced
      tempo states, weighted by a log-normal prior around ``prior_bpm``; a max-product HMM step with a
      narrow Gaussian transition (``transition_states``) keeps the tempo from jumping (octave jumps
      need many updates of contrary evidence);
    - phase: the cumulative score CS[k] = (1 - alpha) onset[k] + alpha max_v W(k - v) CS[v] over
      v in [k - 2 P, k - P / 2] with a log-Gaussian weight of the lag (``tightness``), and its back links;
      the beats heard are the back-traced chain from the best score of the last period, the beats not
      yet heard continue that chain at the tempo's period; a chain another chain's best score overtakes is
      kept until that score is ``chain_margin`` above its own (``engine.music.beatcore.chain_end``: a pickup a
      sixteenth before every beat makes a second chain that scores within a few per cent);
    - beat or off-beat (``engine.music.beatcore.phase_step``, docs/beats.md): after every tempo update the chain
      of the last ``phase_beats`` beats is put against its half-beats on the low-band loudness onsets (the summed
      mel power below ``low_max_hz``: kick and bass, where hi-hats have nothing), each weighted by how fast its
      level falls (``decay_seconds``, ``decay_db``: a kick decays, a sustained bass note does not), summed over
      ``phase_width`` beats either side and put against what a line spread evenly over the beat would give
      (``phase_spread``), scaled by the low band's share of the music (``low_share_db``); the output beats move
      to the half-beats, or back, only when that phase has the evidence by ``phase_margin`` for
      ``phase_confirm`` updates in a row;
    - song change: a clear recent pulse the tracked tempo does not fit, whose onsets have left the tracked
      sixteenth grid (``change_coherence``), restarts the tempo; for ``young_seconds`` after it (and after the
      start) the tempo comb also has the eighth and the sixteenth (``young_levels``).
    """

    min_bpm: float = 60.0
    max_bpm: float = 200.0
    prior_bpm: float = 120.0
    prior_octaves: float = 0.5  # std of the log2-tempo prior
    levels: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0)  # metrical levels (multiples of the period) combed
    obs_gain: float = 4.0  # log-likelihood of the best comb value over the mean one
    jump_cost: float = 12.0  # log cost of a tempo jump (any state from the best one)
    state_step: float = 0.005  # relative spacing of the tempo states
    transition_states: float = 2.0  # std of the tempo transition per update, in states
    tempo_every: int = 30  # frames between tempo updates (at absolute frame multiples)
    acf_seconds: float = 12.0
    min_tempo_s: float = 2.0  # music heard before the first tempo update
    alpha: float = 0.95
    tightness: float = 5.0
    onset_max_hz: float = 6000.0
    threshold_frames: int = 8  # half-width of the moving mean removed before the autocorrelation
    ring_seconds: int = 40  # history kept (ring buffers); must cover the longest look-back asked for
    confidence_smoothing: float = 0.7  # per-update memory of the confidence
    confident_clarity: float = 0.3  # pulse clarity at which the confidence is 1 (clicks ~0.47, songs 0.15-0.3)
    silence_db: float = 0.05  # mean onset (dB per frame) over the last second below which the tempo is kept
    low_max_hz: float = 250.0  # the kick-and-bass band of the phase evidence (kick and bass fundamentals)
    low_exponent: float = 0.3  # loudness of the low band: its summed mel power to this power (Stevens' law)
    phase_beats: float = 16.0  # beats of phase evidence (four bars of four)
    phase_margin: float = 1.0 / 3.0  # evidence to switch: the other phase has twice the low-band onsets
    phase_confirm: int = 2  # checks in a row the evidence must hold (one second)
    phase_spread: float = 1.0  # weight of the low-band onsets spread evenly over the beat against the evidence
    phase_width: float = 0.125  # half-width (beats) of the window summed at a beat and at a half-beat
    decay_seconds: float = 0.1  # a low-band onset counts as a kick by how far its level falls this long after
    decay_db: float = 9.0  # ... a fall of this many dB (or more) is a kick (weight 1), none a sustained note (0)
    low_share_db: tuple[float, float] = (-15.0, -6.0)  # the low band's share of the power at which the evidence
    # counts nothing and fully (kick-and-bass music is within 6 dB; B-Happy's intro of pads is 16-21 dB under)
    phase_floor_db: float = -60.0  # a low-band onset per beat as loud as this level (a quiet room) is no evidence
    change_seconds: float = 4.0  # recent music put against the tracked tempo for a song change (0: no check)
    change_levels: tuple[float, ...] = (1.0, 2.0)  # metrical levels combed on it (4 s hold two periods of 60 BPM)
    change_fit: float = 0.5  # a song change: the tracked period's comb under half the best tempo's (above the mean)
    change_clarity: float = 0.1  # ... while the recent music has a clear pulse (noise ~0.02, songs 0.15-0.3)
    change_confirm: int = 3  # ... at this many tempo updates in a row (1.5 s)
    change_steady: float = 0.1  # ... and no second of it under this low-band loudness of its loudest (no break)
    change_coherence: float = 0.5  # ... and the recent onsets off the tracked sixteenth grid (coherence under this)
    young_seconds: float = 8.0  # while less than this is heard since the start or a song change, the tempo's comb
    young_levels: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)  # ... has the eighth and sixteenth levels too
    last_span: float = 1.25  # the chain's last beat: the best cumulative score in this many periods before now
    chain_margin: float = 0.05  # ... which replaces the chain followed only when it scores this share above it

    def __post_init__(self) -> None:
        if not 0 < self.min_bpm < self.prior_bpm < self.max_bpm:
            raise ConfigError("need 0 < min_bpm < prior_bpm < max_bpm")
        if not 0.0 <= self.alpha < 1.0:
            raise ConfigError("alpha must lie in [0, 1)")
        if self.tempo_every < 1 or self.state_step <= 0 or self.ring_seconds < 16:
            raise ConfigError("tempo_every >= 1, state_step > 0 and ring_seconds >= 16 are needed")
        if self.chain_margin < 0:
            raise ConfigError("chain_margin must be >= 0 (0: no hysteresis)")


class BeatTracker:
    """Feed log-mel frames in order (any block sizes); read the beat grid, tempo and confidence out.

    Pure and deterministic: the state after frames [0, n) does not depend on how they were split.
    Not thread-safe. ``copy()`` gives an independent tracker with the same state.
    """

    def __init__(self, rates: Rates = RATES, cfg: BeatTrackConfig = BeatTrackConfig()) -> None:
        import librosa

        self.rates, self.cfg = rates, cfg
        fps = rates.mel_fps
        freqs = librosa.mel_frequencies(rates.n_mels + 2, fmin=rates.fmin, fmax=rates.fmax)[1:-1]
        self._mask = freqs < cfg.onset_max_hz
        self._low = freqs < cfg.low_max_hz
        floor = (10.0 ** (cfg.phase_floor_db / 10.0)) ** cfg.low_exponent
        self._phase = np.array([cfg.low_exponent, cfg.phase_beats, cfg.phase_margin, floor, cfg.last_span,
                                cfg.phase_spread, cfg.phase_width, int(round(cfg.decay_seconds * fps)),
                                cfg.decay_db, cfg.low_share_db[0], cfg.low_share_db[1], cfg.chain_margin])
        n_states = int(math.floor(math.log(cfg.max_bpm / cfg.min_bpm) / math.log1p(cfg.state_step))) + 1
        bpm = cfg.min_bpm * (1.0 + cfg.state_step) ** np.arange(n_states)
        self._periods = (60.0 * fps / bpm)[::-1].copy()  # increasing period (frames)
        self._logprior = -0.5 * (np.log2(60.0 * fps / self._periods / cfg.prior_bpm) / cfg.prior_octaves) ** 2
        self._levels = np.asarray(cfg.levels, np.float64)
        self._short_levels = np.asarray(cfg.change_levels, np.float64)
        self._young_levels = np.asarray(cfg.young_levels, np.float64)
        self._change = np.array([cfg.change_seconds * fps, cfg.change_fit, cfg.change_clarity, cfg.change_confirm,
                                 cfg.change_steady, cfg.change_coherence, cfg.young_seconds * fps])
        self._ring = cfg.ring_seconds * fps
        self._n_acf = int(cfg.acf_seconds * fps)
        self.reset()

    def reset(self) -> None:
        ring = self._ring
        self._prev = np.zeros(self.rates.n_mels)
        self._ints = np.zeros(8, np.int64)
        self._flt = np.array([60.0 * self.rates.mel_fps / self.cfg.prior_bpm, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0])
        self._odf = np.zeros(ring)
        self._lodf = np.zeros(ring)
        self._loud = np.zeros(ring)
        self._tot = np.zeros((ring, 2))  # per frame: the low band's power, all bands' power
        self._cs = np.zeros(ring)
        self._back = np.full(ring, -1, np.int64)
        self._post = self._logprior.copy()

    def copy(self) -> BeatTracker:
        new = object.__new__(BeatTracker)
        new.__dict__.update(self.__dict__)
        for k in ("_prev", "_ints", "_flt", "_odf", "_lodf", "_loud", "_tot", "_cs", "_back", "_post"):
            setattr(new, k, getattr(self, k).copy())
        return new

    @property
    def n_frames(self) -> int:
        """Mel frames fed so far."""
        return int(self._ints[0])

    @property
    def period(self) -> float:
        """Beat period in mel frames."""
        return float(self._flt[0])

    @property
    def bpm(self) -> float:
        return 60.0 * self.rates.mel_fps / self.period

    @property
    def clarity(self) -> float:
        """Pulse clarity, smoothed over updates: the comb at the tracked period over its mean across tempi,
        relative to the onsets' energy (lag-0 autocorrelation); ~0.47 for clicks, 0.15-0.3 for songs, ~0.02 noise."""
        return float(self._flt[1])

    @property
    def confidence(self) -> float:
        """In [0, 1]: ``clarity`` over ``confident_clarity``, at most 1; it fades in silence (no update)."""
        return min(1.0, self.clarity / self.cfg.confident_clarity)

    def triple_meter(self, seconds: float = 12.0) -> float:
        """How triple the meter of the last ``seconds`` heard is: the onsets' normalised autocorrelation at three
        beats minus its mean at two and four (at the tracked period, and at twice it for a tracker locked to
        the half beat), the larger of the two; > 0 leans triple (a waltz's bar of three), < 0 duple. 0 when
        too little is heard for lags of four beats."""
        fps = self.rates.mel_fps
        n = min(self.n_frames, int(seconds * fps), self._ring)
        x = self._odf[np.arange(self.n_frames - n, self.n_frames) % self._ring] if n else np.zeros(0)
        x = x - x.mean() if n else x
        energy = float(np.dot(x, x)) / max(n, 1)
        if n == 0 or energy <= 0:
            return 0.0

        def acf(lag: float) -> float:
            k = int(round(lag))
            return float(np.dot(x[:-k], x[k:])) / (n - k) / energy

        vals = [acf(3 * m * self.period) - 0.5 * (acf(2 * m * self.period) + acf(4 * m * self.period))
                for m in (1, 2) if 4 * m * self.period < n - fps]
        return max(vals) if vals else 0.0

    def feed(self, mel: np.ndarray) -> None:
        """mel: (f, n_mels) dB frames following the ones fed before."""
        mel = np.ascontiguousarray(mel, np.float64).reshape(-1, self.rates.n_mels)
        if mel.shape[0] == 0:
            return
        c = self.cfg
        fps = self.rates.mel_fps
        feed(mel, self._mask, self._low, self._prev, self._ints, self._flt, self._odf, self._lodf, self._loud,
             self._tot, self._cs, self._back, self._post, self._periods, self._levels, self._logprior, c.tempo_every,
             self._n_acf, c.threshold_frames, int(c.min_tempo_s * fps), c.alpha, c.tightness, c.transition_states,
             c.jump_cost, c.obs_gain, c.silence_db, c.confidence_smoothing, self._phase, c.phase_confirm, self._change,
             self._short_levels, self._young_levels)

    def beats(self, start: float, end: float) -> np.ndarray:
        """(b,) float64 beat positions in absolute mel frames within [start, end), ascending.

        Frames already fed: the back-traced chain of the cumulative score, from its best value in the
        last period. Later frames: that chain carried on at the current period. When the phase check put
        the output on the chain's half-beats (``offbeat_chain``), the beats are the midpoints of that chain."""
        n = self.n_frames
        ring = self._ring
        if n == 0 or end <= start:
            return np.zeros(0)
        if start < n - ring + 4 * self.period:
            raise ValueError(f"beats from frame {start} are no longer in the tracker's history (at {n})")
        p = self.period
        last = self._last()
        if last < 0:
            return np.zeros(0)
        past = []
        j = last
        while j >= 0 and j >= start:
            past.append(j)
            j = int(self._back[j % ring])
        fut = last + p * np.arange(1, max(1, int(math.ceil((end - last) / p))) + 1)
        if self._offset(last):
            before = [float(j)] if j >= 0 else [past[-1] - p]  # one chain beat before start
            chain = np.concatenate([before, np.array(past[::-1], np.float64), fut])
            out = 0.5 * (chain[:-1] + chain[1:])
        else:
            out = np.concatenate([np.array(past[::-1], np.float64), fut])
        return out[(out >= start) & (out < end)]

    def _last(self) -> int:
        """The chain's last beat heard (absolute mel frame; -1: none), as followed (``chain_margin``)."""
        if self.cfg.chain_margin > 0:
            return int(self._ints[I_LOCK]) - 1
        return int(chain_last(self._cs, self.n_frames, self.period, self.cfg.last_span))

    def _offset(self, last: int) -> bool:
        return bool(offset_now(self._lodf, self._loud, self._tot, self._cs, self._back, self.n_frames, last,
                               self.period, self._ints, self._flt, self._phase))

    @property
    def offbeat_chain(self) -> bool:
        """Whether the output beats are the cumulative score's half-beats (the phase check moved them)."""
        n = self.n_frames
        return n > 0 and self._offset(self._last())

    @property
    def last_change(self) -> int | None:
        """The absolute mel frame from which the last song change's music was taken (None: no change yet)."""
        k = int(self._ints[I_SINCE])
        return k if k > 0 else None

    @property
    def phase_evidence(self) -> float:
        """The last phase check's evidence in [-1, 1]: > 0 when the chain's half-beats had more low-band onsets."""
        return float(self._flt[F_EVIDENCE])


@dataclass(frozen=True)
class BeatCue:
    """What the tracker says about one 4-s window: the beats (absolute mel frames, those not yet heard
    carried on at the tracked period), their bump curve at the motion rate and the tracker's confidence."""

    beats: np.ndarray  # (b,) float64 absolute mel frames within the window
    bumps: np.ndarray  # (window_frames,) float64: unit Gaussian bumps (sigma 3 motion frames) at the beats (beat_curve)
    confidence: float  # in [0, 1]
    period: float  # beat period, mel frames
    triple: float = 0.0  # BeatTracker.triple_meter of what was heard: > 0 leans triple meter, < 0 duple
    start: float = 0.0  # the window's first absolute mel frame (beats - start: frames into the window)


def window_beats(tracker: BeatTracker, start: float, end: float, total: int | None = None) -> np.ndarray:
    """Beats (absolute mel frames) in [start, end) from what ``tracker`` has heard.

    ``total``: the music ended after ``total`` frames (all fed): past it the beats are mirrored as
    ``engine.music.streaming.pad_symmetric`` mirrors the music (period 2 * total), so they stay on the padded music's
    beats. Otherwise the frames not yet heard get the tracked chain carried on at the tracked period."""
    if total is None or end <= total:
        return tracker.beats(start, end)
    if total <= 0:
        return np.zeros(0)
    head = tracker.beats(start, total) if start < total else np.zeros(0)
    real = tracker.beats(max(0.0, total - (end - total) - 1.0) if end - total < total else 0.0, total)
    lo = max(float(start), float(total))
    copies = [head]
    for m in range(int(end // (2 * total)) + 1):
        for b in (real + 2 * total * m, 2 * total - 1 - real + 2 * total * m):
            copies.append(b[(b >= lo) & (b < end)])
    out = np.unique(np.concatenate(copies))
    return out[(out >= start) & (out < end)]


def window_cue(tracker: BeatTracker, t: int, rates: Rates = RATES, total: int | None = None) -> BeatCue:
    """The ``BeatCue`` of the window m^t (mel frames [60 t, 60 t + 240)), from what ``tracker`` has heard."""
    start = t * rates.hop_seconds * rates.mel_fps
    beats = window_beats(tracker, start, start + rates.window_mel, total)
    bumps = beat_curve((beats - start) / rates.mel_per_motion, rates.window_frames)
    return BeatCue(beats, bumps, tracker.confidence, tracker.period, tracker.triple_meter(), float(start))
