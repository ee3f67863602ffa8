"""The causal listener: music, speech or quiet, ten times a second, with a confidence and hysteresis.

Per listener frame (0.1 s of log-mel, engine.music.listen_features) the classifier (engine.models.listen)
gives p(music, speech, quiet); an HMM with sticky transitions filters it forward (its causal state changes
only when the evidence holds: that is the hysteresis), and for a span that is heard already a fixed-lag
smoother (forward-backward over the frames heard since) gives the better answer the look-ahead allows.
``node_music`` turns that into the dance decision for one second of a stream at any latency. Pure and
deterministic: the state after mel frames [0, n) does not depend on how they were fed.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..config import RATES, Rates
from ..errors import ConfigError
from ..models.listen import CLASSES, MUSIC, QUIET, ListenerModel
from .listen_features import ListenFeatureConfig, ListenFeatures


@dataclass(frozen=True)
class ListenConfig:
    """The HMM over the classifier's frames and the dance decision of a node."""

    switch_cost: float = 4.0  # nats to leave a state for another (the hysteresis)
    evidence_weight: float = 0.5  # the classifier's log-probabilities are scaled by this (its frames overlap)
    smooth_lag_s: float = 4.0  # the smoother looks at most this far past a frame
    history_s: float = 12.0  # listener frames kept for the smoother
    music_share: float = 0.5  # a second dances when at least this share of it is heard as music
    bridge_s: float = 2.0  # a break shorter than this between two heard stretches of music is still the song

    def __post_init__(self) -> None:
        if self.switch_cost < 0 or not 0 < self.evidence_weight or not 0 < self.music_share <= 1:
            raise ConfigError("listener: switch_cost >= 0, evidence_weight > 0, music_share in (0, 1]")
        if self.history_s < self.smooth_lag_s + 2 or self.bridge_s < 0:
            raise ConfigError("listener: history_s must cover smooth_lag_s and a node; bridge_s >= 0")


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


class Listener:
    """Feed log-mel frames in order; read what is being heard, now or over a second of the stream.

    Listener frame k covers the mel frames up to (k + 1) * frame_hop, music time (k + 1) * frame_hop / mel_fps;
    its features look back up to 4 s, so a change of sound shows in the frames that follow it."""

    def __init__(self, model: ListenerModel, rates: Rates = RATES, cfg: ListenConfig = ListenConfig(),
                 feature_cfg: ListenFeatureConfig = ListenFeatureConfig()) -> None:
        self.model, self.rates, self.cfg = model, rates, cfg
        self.features = ListenFeatures(rates, feature_cfg)
        self.hop = feature_cfg.frame_hop
        self.fps = rates.mel_fps / self.hop  # listener frames per second
        n = len(CLASSES)
        self._log_a = np.full((n, n), -cfg.switch_cost)
        np.fill_diagonal(self._log_a, 0.0)
        self._log_a -= np.log(np.exp(self._log_a).sum(axis=1, keepdims=True))
        self._keep = int(round(cfg.history_s * self.fps))
        self.reset()

    def reset(self) -> None:
        self.features.reset()
        self._alpha = np.full(len(CLASSES), -math.log(len(CLASSES)))  # log filtered posterior
        self._emit: deque[np.ndarray] = deque(maxlen=self._keep)  # scaled log-likelihoods per frame
        self._alphas: deque[np.ndarray] = deque(maxlen=self._keep)
        self.n = 0  # listener frames so far
        self._state = QUIET

    @property
    def n_mel(self) -> int:
        """Mel frames heard."""
        return self.features.n_frames

    def feed(self, mel: np.ndarray) -> None:
        """(f, n_mels) dB frames following those fed before."""
        x = self.features.feed(mel)
        if not x.shape[0]:
            return
        lp = self.model.log_proba(x) * self.cfg.evidence_weight
        for e in lp:
            a = _logsumexp(self._alpha[:, None] + self._log_a, axis=0) + e
            a -= _logsumexp(a)
            self._alpha = a
            self._emit.append(e)
            self._alphas.append(a)
            self.n += 1
            best = int(np.argmax(a))
            if best != self._state and a[best] > math.log(0.5):
                self._state = best

    @property
    def hearing(self) -> Hearing:
        """The causal state now (held until another state has the majority of the posterior)."""
        if self.n == 0:
            return SILENT
        p = np.exp(self._alpha)
        return Hearing(CLASSES[self._state], float(p[self._state]), float(p[MUSIC]))

    def _smoothed(self, first: int, last: int) -> np.ndarray:
        """(last - first, 3) posteriors of listener frames [first, last) (all heard and kept) given what was heard
        up to ``smooth_lag_s`` after each (forward-backward from the stored frames)."""
        n_kept = len(self._alphas)
        base = self.n - n_kept
        end = min(self.n, last + int(round(self.cfg.smooth_lag_s * self.fps)))
        alphas = np.array(self._alphas)[first - base: end - base]
        emits = np.array(self._emit)[first - base: end - base]
        beta = np.zeros(len(CLASSES))
        post = np.empty_like(alphas)
        for i in range(alphas.shape[0] - 1, -1, -1):
            g = alphas[i] + beta
            post[i] = np.exp(g - _logsumexp(g))
            beta = _logsumexp(self._log_a + (emits[i] + beta)[None, :], axis=1)
        return post[: last - first]

    def span(self, t0: float, t1: float) -> Hearing:
        """What was heard over music time [t0, t1) seconds, from everything heard so far: the smoothed posteriors
        of its frames that were heard (and are still kept), the causal state standing in for the frames not
        heard yet. Short breaks between music heard on both sides count as music (``bridge_s``)."""
        if self.n == 0:
            return SILENT
        k0 = max(int(math.ceil(t0 * self.fps - 1e-9)) - 1, 0)
        k1 = max(int(math.ceil(t1 * self.fps - 1e-9)) - 1, k0 + 1)
        base = self.n - len(self._alphas)
        lo, hi = max(k0, base), min(k1, self.n)
        p = np.zeros(len(CLASSES))
        music = np.zeros(0)
        if hi > lo:
            post = self._smoothed(lo, hi)
            music = post[:, MUSIC] >= 0.5
            music = music | self._bridged(lo, hi)
            p += post.sum(axis=0)
        rest = k1 - k0 - max(hi - lo, 0)
        if rest > 0:
            now = np.exp(self._alpha)
            p += rest * now
            music = np.concatenate([music, np.full(rest, self._state == MUSIC)])
        share = float(np.mean(music)) if music.size else 0.0
        state = MUSIC if share >= self.cfg.music_share else int(np.argmax(np.where(np.arange(3) == MUSIC, -1, p)))
        conf = share if state == MUSIC else float(p[state] / max(p.sum(), 1e-12))
        return Hearing(CLASSES[state], conf, share)

    def _bridged(self, lo: int, hi: int) -> np.ndarray:
        """(hi - lo,) bool: frames in a non-music run of at most ``bridge_s`` with music heard on both sides."""
        base = self.n - len(self._alphas)
        post = self._smoothed(base, self.n)[:, MUSIC] >= 0.5
        out = np.zeros(hi - lo, bool)
        max_run = int(round(self.cfg.bridge_s * self.fps))
        i = 0
        while i < post.shape[0]:
            if post[i]:
                i += 1
                continue
            j = i
            while j < post.shape[0] and not post[j]:
                j += 1
            if i > 0 and j < post.shape[0] and j - i <= max_run:
                a, b = max(i + base, lo), min(j + base, hi)
                if b > a:
                    out[a - lo: b - lo] = True
            i = j
        return out


def _logsumexp(x: np.ndarray, axis: int | None = None) -> np.ndarray:
    m = np.max(x, axis=axis, keepdims=True)
    out = m + np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True))
    return out.squeeze(axis) if axis is not None else out.reshape(())
