"""Dance styles: genre families, the operator's style setting, candidate masks and the `auto` family decision."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..errors import ConfigError
from ..models.style_heads import StyleHeads

BALLROOM = "ballroom"
STREET = "street"
AUTO = "auto"
FAMILIES: dict[str, tuple[str, ...]] = {
    BALLROOM: ("waltz", "rumba", "cha-cha", "tango"),
    STREET: ("breaking", "pop", "lock", "middle hip-hop", "LA hip-hop", "house", "waack", "krump", "street jazz",
             "ballet jazz"),
}
"""Each family's genres: ballroom (Dance with Melody, with music), street (AIST++ solo dance, motion only)."""

SOURCE_FAMILY = {"dance-with-melody": BALLROOM, "aist++": STREET}
"""The family of a performance whose genre is in no family, by its source."""


def family_of(genre: str | None, source: str = "") -> str | None:
    """The family of a genre (by name; else by the performance's source), None when neither says."""
    for fam, genres in FAMILIES.items():
        if genre in genres:
            return fam
    return SOURCE_FAMILY.get(source)


@dataclass(frozen=True)
class StyleSetting:
    """What the operator asked for: ``kind`` "auto", "family" or "genre", and the family or genre ``name``."""

    kind: str
    name: str

    @property
    def label(self) -> str:
        """As the operator writes it (``auto``, ``ballroom``, ``waltz``)."""
        return AUTO if self.kind == AUTO else self.name


def library_styles(genres: Sequence[str | None], families: Sequence[str | None]) -> list[str]:
    """The style settings a library allows: ``auto``, its families, then its genres (each sorted)."""
    fams = sorted({f for f in families if f})
    return [AUTO, *fams, *sorted({g for g in genres if g} - set(fams))]


def parse_style(text: str, genres: Sequence[str | None], families: Sequence[str | None]) -> StyleSetting:
    """``text`` (a genre, a family or ``auto``, any case) against the clips' genres and families (C,).

    ConfigError naming the styles the library has when it names none of them (or a family or genre
    without clips in this library)."""
    want = text.strip()
    low = want.lower()
    styles = library_styles(genres, families)
    if low == AUTO:
        return StyleSetting(AUTO, AUTO)
    fams = {f for f in families if f}
    for f in fams:
        if f.lower() == low:
            return StyleSetting("family", f)
    for g in {g for g in genres if g}:
        if g.lower() == low:
            return StyleSetting("genre", g)
    raise ConfigError(f"unknown style {want!r}; this library has: {', '.join(styles)}")


def style_mask(setting: StyleSetting, genres: Sequence[str | None], families: Sequence[str | None],
               family: str | None = None) -> np.ndarray:
    """(C,) bool: the clips the setting allows. Under ``auto`` ``family`` is the family decided for this hop
    (None: every clip). A mask that would be empty allows every clip (a library without that family)."""
    if setting.kind == "genre":
        mask = np.array([g == setting.name for g in genres], bool)
    elif setting.kind == "family":
        mask = np.array([f == setting.name for f in families], bool)
    elif family is not None:
        mask = np.array([f == family for f in families], bool)
    else:
        mask = np.ones(len(genres), bool)
    return mask if mask.any() else np.ones(len(genres), bool)


# ------------------------------------------------------------------ selection terms that transfer to any music
def octave_deviation(music_bpm: float, clip_bpm: np.ndarray) -> np.ndarray:
    """(C,) in [0, 0.5]: how far the warp rate music/clip is from a power of two, in octaves
    (|log2 r - round(log2 r)|: 0 when the clip plays at 1x, 2x or 0.5x). 0 where either tempo is unknown (<= 0)."""
    c = np.asarray(clip_bpm, np.float64)
    out = np.zeros(c.shape)
    if not music_bpm > 0 or not math.isfinite(music_bpm):
        return out
    ok = c > 0
    r = np.log2(music_bpm / c[ok])
    out[ok] = np.abs(r - np.round(r))
    return out


def music_energy(mel: np.ndarray) -> float:
    """Onset energy of a mel window (F, 96) dB: the mean positive change of the bands from frame to frame."""
    m = np.asarray(mel, np.float64)
    if m.shape[0] < 2:
        return 0.0
    return float(np.maximum(np.diff(m, axis=0), 0.0).mean())


def motion_energy(joints: np.ndarray, fps: int) -> np.ndarray:
    """(N,) mean joint speed in metres/s of motion windows (N, T, J, 3) (root-relative or world)."""
    j = np.asarray(joints, np.float64)
    if j.shape[1] < 2:
        return np.zeros(j.shape[0])
    return np.linalg.norm(np.diff(j, axis=1), axis=-1).mean(axis=(1, 2)) * fps


def percentile_of(x: float | np.ndarray, reference_sorted: np.ndarray) -> np.ndarray:
    """Where ``x`` falls in a sorted reference distribution, in [0, 1] (0.5 when the reference is empty)."""
    ref = np.asarray(reference_sorted, np.float64)
    x = np.asarray(x, np.float64)
    if ref.size == 0:
        return np.full(x.shape, 0.5)
    lo = np.searchsorted(ref, x, side="left")
    hi = np.searchsorted(ref, x, side="right")
    return (lo + hi) / (2.0 * ref.size)


# ------------------------------------------------------------------ auto: the family decided from the music
def knn_distance(x: np.ndarray, ref: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean distance of each x (N, D) to its k nearest rows of ref (R, D), and their indices (N, k)."""
    d = np.linalg.norm(np.asarray(x, np.float64)[:, None] - np.asarray(ref, np.float64)[None], axis=2)
    k = max(1, min(k, ref.shape[0]))
    idx = np.argpartition(d, k - 1, axis=1)[:, :k]
    return np.take_along_axis(d, idx, 1).mean(axis=1), idx


def calibrate_threshold(ref: np.ndarray, ref_perf: np.ndarray, k: int, quantile: float) -> float:
    """The ``quantile`` of the reference windows' own k-NN distances to the windows of *other*
    performances (leave one performance out): how far a ballroom song lies from the others."""
    out = []
    for p in np.unique(ref_perf):
        m = ref_perf == p
        if m.all():
            continue
        out.append(knn_distance(ref[m], ref[~m], k)[0])
    if not out:
        return math.inf
    return float(np.quantile(np.concatenate(out), quantile))


@dataclass(frozen=True)
class AutoConfig:
    """How ``auto`` decides the family: k nearest reference windows, the calibration quantile, the
    smoothing time constant (hops), the hysteresis half-band and the tempo-agreement weight (per octave)."""

    k: int = 8
    quantile: float = 0.63
    tau_hops: float = 2.0
    hysteresis: float = 0.2
    tempo_weight: float = 3.0
    meter_weight: float = 0.0  # score taken off per unit of BeatCue.triple (triple meter: ballroom's waltz)
    clip: float = 1.0  # the score is clipped to [-clip, clip] before smoothing


class AutoFamily:
    """Decides ballroom or street per hop from s_m (and the tracked tempo), with memory: not thread-safe.

    With ``heads`` (engine.models.style_heads, fit on songs of both families) the score is the family head's
    logit of street against ballroom from s_m and the window's style features. Without them (a model folder
    without a style-heads file): score = log(d / d*) + w * octave_deviation(music tempo, tempo of the nearest
    reference songs) (the least over the k, tempo 0 = unknown: no term), d the mean S_m distance to the k nearest
    windows of the ballroom music the style model was trained on, d* the calibrated threshold. The score, clipped to
    [-1, 1], is smoothed
    (exponentially, ``tau_hops``) and the family flips only when the smoothed score leaves the band
    [-hysteresis, +hysteresis] on the other side: above it street, below it ballroom. No reference (a
    library without ballroom music): street where the library has street clips."""

    def __init__(self, ref: np.ndarray, ref_perf: np.ndarray, ref_tempo: np.ndarray, cfg: AutoConfig = AutoConfig(),
                 has_street: bool = True, has_ballroom: bool = True, heads: StyleHeads | None = None) -> None:
        self.cfg = cfg
        self.heads = heads
        self.ref = np.asarray(ref, np.float64)
        self.ref_tempo = np.asarray(ref_tempo, np.float64)
        self.has_street, self.has_ballroom = has_street, has_ballroom
        self._ref_perf = np.asarray(ref_perf)
        self.reset()

    @cached_property
    def threshold(self) -> float:
        """d*, calibrated on first use (the heads' score does not need it)."""
        if not self.ref.shape[0]:
            return math.inf
        return calibrate_threshold(self.ref, self._ref_perf, self.cfg.k, self.cfg.quantile)

    def reset(self) -> None:
        self.smoothed: float | None = None
        self.family = BALLROOM if self.has_ballroom and self.ref.shape[0] and not self.has_street else (
            STREET if self.has_street else BALLROOM)
        self._start = True
        self.last_score = 0.0

    def state(self) -> tuple[float | None, str, bool, float]:
        return (self.smoothed, self.family, self._start, self.last_score)

    def set_state(self, st: tuple[float | None, str, bool, float]) -> None:
        self.smoothed, self.family, self._start, self.last_score = st

    def score(self, s_m: np.ndarray, music_bpm: float = 0.0, triple: float = 0.0,
              feats: np.ndarray | None = None) -> float:
        """The unsmoothed score of one window's s_m (32,) (> 0: street); ``triple``: the tracker's triple-meter
        strength (engine.music.beattrack.BeatTracker.triple_meter); ``feats``: the window's style features
        (engine.music.style_features), which the heads need."""
        if self.heads is not None and feats is not None:
            return float(self.heads.family_logit(np.asarray(s_m)[None], feats)[0])
        if self.ref.shape[0] == 0 or not math.isfinite(self.threshold) or self.threshold <= 0:
            return math.inf
        d, idx = knn_distance(np.asarray(s_m)[None], self.ref, self.cfg.k)
        s = math.log(max(float(d[0]), 1e-9) / self.threshold)
        if self.cfg.tempo_weight > 0 and music_bpm > 0:
            dev = octave_deviation(music_bpm, self.ref_tempo[idx[0]])
            known = self.ref_tempo[idx[0]] > 0
            if known.any():
                s += self.cfg.tempo_weight * float(dev[known].min())
        return s - self.cfg.meter_weight * triple

    def decide(self, s_m: np.ndarray, music_bpm: float = 0.0, triple: float = 0.0,
               feats: np.ndarray | None = None) -> str:
        """The family for this hop."""
        if not (self.has_street and self.has_ballroom):
            return self.family
        s = self.score(s_m, music_bpm, triple, feats)
        self.last_score = s
        if not math.isfinite(s):
            self.family = STREET
            return self.family
        c = self.cfg.clip
        s = min(max(s, -c), c)  # one odd window moves the smoothed score by at most clip / tau_hops
        a = 1.0 / max(self.cfg.tau_hops, 1.0)
        self.smoothed = s if self.smoothed is None else self.smoothed + a * (s - self.smoothed)
        h = self.cfg.hysteresis
        if self._start:  # the first hop decides on its own score, then the band holds it
            self.family = STREET if self.smoothed > 0 else BALLROOM
            self._start = False
        elif self.family == BALLROOM and self.smoothed > h:
            self.family = STREET
        elif self.family == STREET and self.smoothed < -h:
            self.family = BALLROOM
        return self.family


class GenreChoice:
    """The ballroom genre per hop from the style heads' genre log-probabilities, with memory: not thread-safe.

    The log-probabilities of the genres in ``available`` (those the clip index has clips of) are smoothed
    exponentially (``tau_hops``); the genre is their argmax, kept until another genre's smoothed log-probability
    exceeds it by ``margin``. None when no genre of the heads is available."""

    def __init__(self, heads: StyleHeads, available: set[str], tau_hops: float = 4.0, margin: float = 0.1) -> None:
        self.heads = heads
        self.cols = np.array([i for i, g in enumerate(heads.genres) if g in available], np.int64)
        self.tau_hops, self.margin = max(float(tau_hops), 1.0), float(margin)
        self.masks: dict[str, np.ndarray] = {}  # (C,) bool per genre, set by for_clips
        self.reset()

    @staticmethod
    def for_clips(heads: StyleHeads, genres: Sequence[str | None], families: Sequence[str | None],
                  tau_hops: float = 4.0, margin: float = 0.1) -> GenreChoice:
        """A choice among the ballroom genres the clips (C,) have, with each genre's clip mask built once."""
        available = {g for g, f in zip(genres, families, strict=True) if f == BALLROOM and g}
        choice = GenreChoice(heads, available, tau_hops, margin)
        choice.masks = {g: np.array([x == g for x in genres], bool) for g in available}
        return choice

    def restrict(self, mask: np.ndarray, s_m: np.ndarray, feats: np.ndarray) -> tuple[np.ndarray, str | None]:
        """``mask`` (C,) narrowed to the genre decided for this hop (unchanged where that leaves no clip), and the
        genre (None: none decided)."""
        genre = self.decide(s_m, feats)
        if genre is None or genre not in self.masks:
            return mask, genre
        narrow = mask & self.masks[genre]
        return (narrow if narrow.any() else mask), genre

    def reset(self) -> None:
        self.smoothed: np.ndarray | None = None
        self.genre: str | None = None
        self._pos: int | None = None  # the genre's position in ``cols``

    def state(self) -> tuple[np.ndarray | None, int | None]:
        return (None if self.smoothed is None else self.smoothed.copy(), self._pos)

    def set_state(self, st: tuple[np.ndarray | None, int | None]) -> None:
        self.smoothed, self._pos = (None if st[0] is None else st[0].copy()), st[1]
        self.genre = None if self._pos is None else self.heads.genres[int(self.cols[self._pos])]

    def decide(self, s_m: np.ndarray, feats: np.ndarray) -> str | None:
        """The genre for this hop (None: the heads know no genre the index has)."""
        if not self.cols.size:
            return None
        lp = self.heads.genre_log_proba(s_m, feats)[0][self.cols]
        a = 1.0 / self.tau_hops
        self.smoothed = lp if self.smoothed is None else self.smoothed + a * (lp - self.smoothed)
        best = int(np.argmax(self.smoothed))  # position in cols
        if self._pos is None or float(self.smoothed[best]) > float(self.smoothed[self._pos]) + self.margin:
            self._pos = best
        self.genre = self.heads.genres[int(self.cols[self._pos])]
        return self.genre
