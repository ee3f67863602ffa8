"""The causal listener: music, speech or quiet, ten times a second, with a confidence and hysteresis.

Per listener frame (0.1 s of log-mel, engine.music.listen_features) the classifier (engine.models.listen)
gives p(music, speech, quiet); an HMM with sticky transitions filters it forward (its causal state changes
only when the evidence holds: that is the hysteresis), and for a span that is heard already a smoother
(forward-backward over the frames kept, given everything heard since) gives the better answer the look-ahead
allows. ``span`` turns that into the dance decision for one second of a stream at any latency. Pure and
deterministic: the state after mel frames [0, n) does not depend on how they were fed.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..config import RATES, Rates
from ..errors import ConfigError
from ..models.listen import CLASSES, MUSIC, QUIET, SPEECH, ListenerModel
from .listen_features import ListenFeatures
from .listencore import smooth


@dataclass(frozen=True)
class ListenConfig:
    """The HMM over the classifier's frames and the dance decision of a node."""

    switch_cost: float = 4.0  # nats to change between speech and quiet (the hysteresis)
    # music_on_cost, music_off_cost and evidence_weight were chosen for the hidden-layer heads on a 3x3x3 grid, by
    # leave-one-out over the 56 pieces of bench_listen --part songs (the most pieces idle in at most 10 % of 4-s
    # windows at both latencies, then the fastest starts and stops on every 4th mix, offset 0, with every stop within
    # 2 s and no speech danced); 55 of 56 pieces chose these, one (0.5, 0.5, 4.0)
    music_on_cost: float = 1.0  # nats to change to music
    music_off_cost: float = 5.0  # nats to change from music (once it settled)
    # music after quiet is first heard in an onset state that leaves as cheaply as it came (music_on_cost) and
    # settles into music proper after about music_settle_s seconds (0: no onset state, music is sticky from its
    # first frame): a new sound after quiet gives ambiguous evidence for its first half second (its features'
    # windows restart), and a sticky music state entered on it danced a second of the speech that followed. 1 s
    # was chosen with the costs above, on the same grid with music_settle_s 0, 1, 2 and the added rule that no
    # calibration mix dances a second between its songs (bench/baselines/calibrate_listener_onset.jsonl): 55 of 56
    # pieces chose (0.3, 1.0, 5.0, 1.0), one (0.3, 1.0, 4.0, 1.0)
    music_settle_s: float = 1.0
    evidence_weight: float = 0.3  # the classifier's log-probabilities are scaled by this (its frames overlap)
    history_s: float = 12.0  # listener frames kept for the smoother
    music_share: float = 0.5  # a second dances when at least this share of it is heard as music
    bridge_s: float = 2.0  # a break shorter than this between two heard stretches of music is still the song
    align_s: float = 0.5  # a heard second is judged on the frames this much later (the features look back)

    def __post_init__(self) -> None:
        if min(self.switch_cost, self.music_on_cost, self.music_off_cost, self.music_settle_s) < 0 \
                or not 0 < self.evidence_weight or not 0 < self.music_share <= 1:
            raise ConfigError("listener: costs >= 0, music_settle_s >= 0, evidence_weight > 0, music_share in (0, 1]")
        if self.history_s < self.bridge_s + 6 or self.bridge_s < 0 or not 0 <= self.align_s <= 2:
            raise ConfigError("listener: history_s must cover bridge_s and the look-ahead; bridge_s >= 0, "
                              "align_s in [0, 2]")


@dataclass(frozen=True)
class Hearing:
    """What was heard: ``state`` (music, speech or quiet) with its ``confidence`` (the posterior, 0..1)."""

    state: str
    confidence: float
    music: float = 0.0  # the share of the span heard as music

    @property
    def is_music(self) -> bool:
        return self.state == CLASSES[MUSIC]


SILENT = Hearing(CLASSES[QUIET], 1.0, 0.0)


ONSET = len(CLASSES)
"""The HMM's fourth state (with ``music_settle_s`` > 0): music just heard after quiet, not yet settled; it is heard
as music."""


def transitions(cfg: ListenConfig, fps: float = 10.0) -> np.ndarray:
    """(S, S) row-stochastic transition matrix of the listener's HMM from the costs of ``cfg``: S = 3 (music,
    speech, quiet), or 4 with the music onset state (``music_settle_s`` > 0; ``fps`` listener frames per second)."""
    n = len(CLASSES)
    cost = np.full((n, n), cfg.switch_cost)
    cost[:, MUSIC] = cfg.music_on_cost
    cost[MUSIC, :] = cfg.music_off_cost
    np.fill_diagonal(cost, 0.0)
    if cfg.music_settle_s > 0:
        # music after quiet is entered through the onset state, which leaves as cheaply as it came; it settles
        # with probability 1 - exp(-1 / (fps * music_settle_s)) per frame (before the rows are normalised). Music
        # after speech is entered as before: the features' windows did not restart, so its evidence is not a new
        # sound's first half second
        cost = np.pad(cost, ((0, 1), (0, 1)), constant_values=np.inf)
        cost[QUIET, ONSET], cost[QUIET, MUSIC] = cost[QUIET, MUSIC], np.inf
        cost[ONSET, :n] = cfg.music_on_cost
        cost[ONSET, ONSET] = 0.0
        cost[ONSET, MUSIC] = -math.log(-math.expm1(-1.0 / (fps * cfg.music_settle_s)))
    a = np.exp(-cost)
    return a / a.sum(axis=1, keepdims=True)


class Listener:
    """Feed log-mel frames in order; read what is being heard, now or over a second of the stream.

    Listener frame k covers the mel frames up to (k + 1) * frame_hop, music time (k + 1) * frame_hop / mel_fps;
    its features look back up to 4 s over the current sound, so a change of sound shows in the frames after it."""

    def __init__(self, model: ListenerModel, rates: Rates = RATES, cfg: ListenConfig = ListenConfig()) -> None:
        self.model, self.rates, self.cfg = model, rates, cfg
        self.features = ListenFeatures(rates)  # the settings the model was trained on (checked at its load)
        self.hop = self.features.cfg.frame_hop
        self.fps = rates.mel_fps / self.hop  # listener frames per second
        self._a = transitions(cfg, self.fps)
        self._cls = [MUSIC, SPEECH, QUIET, MUSIC][: self._a.shape[0]]  # each HMM state's class
        self._keep = int(round(cfg.history_s * self.fps))
        self.reset()

    def reset(self) -> None:
        self.features.reset()
        s = len(self._cls)
        self._alpha = np.full(s, 1.0 / s)  # filtered posterior over the HMM's states
        self._emit: deque[np.ndarray] = deque(maxlen=self._keep)  # scaled likelihoods per frame (per state)
        self._alphas: deque[np.ndarray] = deque(maxlen=self._keep)  # filtered posteriors per frame (per state)
        self.n = 0  # listener frames so far
        self._state = QUIET
        self._post: tuple[int, np.ndarray] | None = None  # (n, smoothed posteriors of the kept frames)

    @property
    def n_mel(self) -> int:
        """Mel frames heard."""
        return self.features.n_frames

    def feed(self, mel: np.ndarray) -> None:
        """(f, n_mels) dB frames following those fed before."""
        x = self.features.feed(mel)
        if x.shape[0]:
            self.filter(self.model.log_proba(x))

    def filter(self, log_proba: np.ndarray) -> None:
        """(k, 3) the classifier's log-probabilities of the next k listener frames into the HMM (``feed`` computes
        them; a calibration replays stored ones through the same filter)."""
        if not log_proba.shape[0]:
            return
        lp = np.asarray(log_proba, np.float64) * self.cfg.evidence_weight
        emit = np.exp(lp - lp.max(axis=1, keepdims=True))[:, self._cls]
        a, at = self._alpha, self._a
        for e in emit:
            a = (a @ at) * e
            a = a / a.sum()
            self._emit.append(e)
            self._alphas.append(a)
            self.n += 1
            p = self._classes(a)
            best = int(np.argmax(p))
            if best != self._state and p[best] > 0.5:
                self._state = best
        self._alpha = a

    def _classes(self, a: np.ndarray) -> np.ndarray:
        """(..., S) posteriors over the HMM's states -> (..., 3) over the classes (the onset state is music)."""
        if a.shape[-1] == len(CLASSES):
            return a
        out = a[..., : len(CLASSES)].copy()
        out[..., MUSIC] += a[..., ONSET]
        return out

    @property
    def hearing(self) -> Hearing:
        """The causal state now (held until another state has the majority of the posterior)."""
        if self.n == 0:
            return SILENT
        p = self._classes(self._alpha)
        return Hearing(CLASSES[self._state], float(p[self._state]), float(p[MUSIC]))

    def _smoothed(self) -> np.ndarray:
        """(kept, 3) class posteriors of the kept listener frames given everything heard (a backward pass from the
        last frame over the stored forward messages; computed once per frame count)."""
        if self._post is not None and self._post[0] == self.n:
            return self._post[1]
        fwd = np.array(self._alphas)
        post = np.empty_like(fwd)
        smooth(self._a, np.array(self._emit), fwd, post)
        post = self._classes(post)
        self._post = (self.n, post)
        return post

    def span(self, t0: float, t1: float) -> Hearing:
        """What was heard over music time [t0, t1) seconds, from everything heard so far: the smoothed posteriors
        of its frames that were heard (and are still kept), the causal state standing in for the frames not
        heard yet. Short breaks between music heard on both sides count as music (``bridge_s``). Once a span
        is heard ``align_s`` past its end it is judged on its frames ``align_s`` later, where the evidence of
        what played in it lies (the features describe the sound before their frame)."""
        if self.n == 0:
            return SILENT
        k0 = max(int(math.ceil(t0 * self.fps - 1e-9)) - 1, 0)
        k1 = max(int(math.ceil(t1 * self.fps - 1e-9)) - 1, k0 + 1)
        shift = int(round(self.cfg.align_s * self.fps))
        if k1 + shift <= self.n:  # heard with the look-ahead the alignment needs: judge on the later frames
            k0, k1 = k0 + shift, k1 + shift
        base = self.n - len(self._emit)
        lo, hi = max(k0, base), min(k1, self.n)
        p = np.zeros(len(CLASSES))
        music = np.zeros(0, bool)
        if hi > lo:
            post = self._smoothed()
            is_music = _bridge(post[:, MUSIC] >= 0.5, int(round(self.cfg.bridge_s * self.fps)))
            music = is_music[lo - base: hi - base]
            p += post[lo - base: hi - base].sum(axis=0)
        rest = k1 - k0 - max(hi - lo, 0)
        if rest > 0:
            p += rest * self._classes(self._alpha)
            music = np.concatenate([music, np.full(rest, self._state == MUSIC)])
        share = float(np.mean(music)) if music.size else 0.0
        if share >= self.cfg.music_share:
            return Hearing(CLASSES[MUSIC], share, share)
        state = SPEECH if p[SPEECH] >= p[QUIET] else QUIET
        return Hearing(CLASSES[state], float(p[state] / max(p.sum(), 1e-12)), share)


def _bridge(music: np.ndarray, max_run: int) -> np.ndarray:
    """``music`` (n,) bool with every non-music run of at most ``max_run`` frames between music frames filled."""
    out = music.copy()
    idx = np.flatnonzero(music)
    if idx.size > 1:
        gaps = np.diff(idx) - 1
        for i in np.flatnonzero((gaps > 0) & (gaps <= max_run)):
            out[idx[i] + 1: idx[i + 1]] = True
    return out
