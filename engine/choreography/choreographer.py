"""The step-wise ChoreoGraph engine: feed one 4-s music window per second, get one blended node back."""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import RATES, VARIANTS, EngineConfig, Rates
from ..models.numpy_infer import MusicInference
from ..models.style_heads import StyleHeads
from ..models.warper import sample_frames
from ..music.beattrack import BeatCue
from ..music.style_features import cue_bpm, style_features
from .beatfit import frame_fit
from .blend import (
    best_yaw,
    bone_inertialization,
    floor_lift,
    inertial_offset,
    inertial_weights,
    topological,
    yaw_matrix,
    yaw_rotate,
)
from .clipindex import ClipIndex
from .dtw import warp_batch
from .idle import DEFAULT_IDLE, IdleConfig, IdlePlay, IdlePlayer
from .nodes import DANCE, HELD, IDLE, Node, Segment
from .stillness import node_speed, slow_speeds, stillness
from .styles import (
    AUTO,
    BALLROOM,
    AutoConfig,
    AutoFamily,
    GenreChoice,
    StyleSetting,
    octave_deviation,
    parse_style,
    percentile_of,
    style_mask,
)
from .styles import music_energy as window_energy
from .target import tempo_target
from .variety import RecentUse, select_top_k

__all__ = ["DANCE", "HELD", "IDLE", "VARIANTS", "Choreographer", "EngineConfig", "Node", "Segment", "tempo_target"]

log = logging.getLogger(__name__)


@dataclass
class _Chosen:
    """The node last emitted and the end of its output motion (what the next switch inertializes from).

    An idle node has no segment (``seg`` None, ``k`` and ``a`` -1)."""

    seg: Segment | None
    k: int
    a: int
    yaw: float
    last_local: np.ndarray  # (J, 3) last output frame, root-relative, after rotation and inertialization
    last_beat: int  # last beat frame in node (0..19) or -20 when none
    root_vel: np.ndarray  # (3,) last horizontal root step (metres per output frame)
    last_height: float  # root height of the last frame (metres)
    local_vel: np.ndarray  # (J, 3) last output step of the root-relative joints (metres per frame)
    height_vel: float  # last output step of the root height (metres per frame)


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


@dataclass
class Choreographer:
    """Owns the Dynamic Graph and the blending state. Not thread-safe: one worker owns it."""

    index: ClipIndex
    models: MusicInference
    cfg: EngineConfig = EngineConfig()
    rates: Rates = RATES
    t: int = 0
    segments: deque[Segment] = field(default_factory=deque)
    _prev: _Chosen | None = None
    _root_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _rng: np.random.Generator | None = None
    idle_cfg: IdleConfig = DEFAULT_IDLE
    heads: StyleHeads | None = None  # the music's style heads (family, ballroom genre); None: S_m distance only

    def __post_init__(self) -> None:
        self.k = min(self.cfg.k, self.index.n_clips)
        if self.cfg.k > self.index.n_clips:
            log.info("k=%d is larger than the library (%d clips): using all clips", self.cfg.k, self.index.n_clips)
        self._rng = np.random.default_rng(self.cfg.seed)
        # the beat-fit term (beatfit.py): the re-timing variant on the tracker's beats only
        self._beat_fit = self.cfg.lambda_beat > 0 and self.cfg.variant == "choreograph" \
            and self.cfg.tempo_target != "tm"
        fps = self.rates.motion_fps
        self._leak = 1.0 - 1.0 / (self.cfg.root_tau_s * fps) if self.cfg.root_tau_s > 0 else 1.0
        w = self.rates.window_frames
        self._mid = self.rates.window_frames // 2 + np.arange(w, dtype=np.float64)
        self._inertia = inertial_weights(fps, int(round(self.cfg.inertia_s * fps)))  # (h0, h1) of a switch
        self._idle_move = inertial_weights(fps, int(round(self.idle_cfg.move_seconds * fps)))  # stretch to stretch
        self._parents = tuple(self.models.skeleton.parents)  # the joints' tree: switches turn bones (blend.py)
        self._order = topological(self._parents)
        ix = self.index
        keep = ~np.isin([ix.names[p] for p in ix.music_ref_perf], list(self.cfg.style_ref_exclude)) \
            if ix.music_ref_perf.size else np.zeros(0, bool)
        fams = set(ix.family)
        c = self.cfg
        heads = self.heads if c.style_heads else None
        self.auto = AutoFamily(ix.music_ref[keep], ix.music_ref_perf[keep], ix.music_ref_tempo[keep],
                               AutoConfig(c.auto_k, c.auto_quantile, c.auto_tau_hops,
                                          c.auto_head_hysteresis if heads is not None else c.auto_hysteresis,
                                          c.auto_tempo_weight, c.auto_meter_weight,
                                          c.auto_head_clip if heads is not None else 1.0),
                               has_street="street" in fams, has_ballroom="ballroom" in fams, heads=heads)
        self.genre = GenreChoice.for_clips(heads, ix.genre, ix.family, c.genre_tau_hops, c.genre_margin) \
            if heads is not None else None
        self.genre_now: str | None = None  # the ballroom genre the heads chose for the last step (None: none)
        self.recent = RecentUse(len(ix.names), c.repeat_tau_s / self.rates.hop_seconds)  # variety (eq. 4's extra)
        self._energy_pct = percentile_of(ix.energy, np.sort(ix.energy))  # (C,) clip motion energy percentiles
        self._slow = slow_speeds(ix, c.still_quantile)  # (C,) the stillness term's speed of each clip's family
        self._music_energy_ref = np.sort(ix.music_ref_energy)
        self.family: str | None = None  # the family of the last step's mask (auto: the decided one)
        self._setting(parse_style(self.cfg.style, ix.genre, ix.family))
        self._mask = self._style_mask(None)
        self.idle = IdlePlayer(ix.idle, fps, self.idle_cfg) if ix.idle is not None else None

    def set_style(self, style: str | StyleSetting) -> StyleSetting:
        """Change the style setting (a genre, a family or auto); the next step selects with it and the
        Dynamic Graph's next choice takes only clips it allows. ConfigError for a style the library lacks."""
        ix = self.index
        self._setting(style if isinstance(style, StyleSetting) else parse_style(style, ix.genre, ix.family))
        self._forget_style()
        return self.style

    def _setting(self, style: StyleSetting) -> None:
        """Take a style setting: what it allows is derived once per setting, not at every step (``_style_mask``)."""
        ix = self.index
        self.style = style
        self._masks: dict[str | None, np.ndarray] = {}  # (C,) bool per family decided under this setting
        self._setting_family: str | None = style.name if style.kind == "family" else None
        if style.kind == "genre":
            fams = {f for g, f in zip(ix.genre, ix.family, strict=True) if g == style.name}
            self._setting_family = fams.pop() if len(fams) == 1 else None

    def _style_mask(self, family: str | None) -> np.ndarray:
        """(C,) bool, the clips the setting allows with ``family`` decided (styles.style_mask), built once each."""
        if family not in self._masks:
            ix = self.index
            self._masks[family] = style_mask(self.style, ix.genre, ix.family, family)
        return self._masks[family]

    def _forget_style(self) -> None:
        """The family and genre decisions start over (a new style setting, or music after an idle)."""
        self.auto.reset()
        if self.genre is not None:
            self.genre.reset()
        self.genre_now = None

    @property
    def style_label(self) -> str:
        return self.style.label

    def reset(self) -> None:
        self.t = 0
        self.segments.clear()
        self._prev = None
        self._root_pos = np.zeros(3)
        self._rng = np.random.default_rng(self.cfg.seed)
        self._forget_style()
        self.family = None
        self.recent.reset()
        if self.idle is not None:
            self.idle.reset()

    # ------------------------------------------------------------- the step
    def step(self, mel_window: np.ndarray, target: np.ndarray | BeatCue | None = None) -> Node:
        """Feed m^t (240, 96) dB, the 4-s window starting at second t; returns the node for second t.

        ``target``: the beat tracker's ``BeatCue`` for the window (``engine.music.streaming.MusicTracker``), combined
        with T_m's density as ``cfg.tempo_target`` says (``tempo_target``); an (80,) array replaces the
        target outright; None: T_m's density alone.
        """
        t = self.t
        s_m, beat_pred = self.models.music_style_and_beats(mel_window[None])
        bpm = self._music_bpm(target)
        triple = float(target.triple) if isinstance(target, BeatCue) and bpm > 0 else 0.0
        feats = None
        if self.genre is not None and (self.style.kind == AUTO or self.style.name == BALLROOM):
            feats = style_features(mel_window, target if isinstance(target, BeatCue) else None, self.rates)[None]
        self._set_mask(s_m[0], bpm, triple, feats)
        seg = self._insert(t, mel_window, s_m[0], float(beat_pred[0]), target, bpm)
        self.segments.append(seg)
        while self.segments and self.segments[0].t < t - 3:
            self.segments.popleft()
        fit = frame_fit(target, self.rates) if self._beat_fit and isinstance(target, BeatCue) else None
        node = self._choose(t, s_m[0], fit)
        self.t += 1
        return node

    def snapshot(self) -> tuple[Any, ...]:
        """The state one ``step`` may change (graph, previous choice, root), for ``restore`` after a failed step."""
        return (self.t, tuple(self.segments), self._prev, self._root_pos.copy(), self.auto.state(), self.family,
                self._mask, self.idle.play if self.idle is not None else None,
                self.genre.state() if self.genre is not None else None, self.genre_now, self.recent.counts.copy())

    def restore(self, snap: tuple[Any, ...], t: int | None = None) -> None:
        """Put back a ``snapshot``; ``t``: the second the next step is for (default: the snapshot's)."""
        t0, segments, prev, root, auto, self.family, self._mask, idle, genre, self.genre_now, usage = snap
        if self.idle is not None:
            self.idle.play = idle
        self.auto.set_state(auto)
        if self.genre is not None and genre is not None:
            self.genre.set_state(genre)
        self.recent.counts = usage.copy()
        self.segments = deque(segments)
        self._prev = prev
        self._root_pos = root.copy()
        self.t = t0 if t is None else t

    @property
    def n_graph_nodes(self) -> int:
        """Candidate nodes the Dynamic Graph holds: K per segment kept (at most 4K: segments expire after t-3)."""
        return int(sum(seg.clips.shape[0] for seg in self.segments))

    def active_segments(self) -> list[Segment]:
        """Segments whose node for the current second is a candidate (inserted t-3..t)."""
        ages = (0,) if self.cfg.variant == "motion-graph" else (0, 1, 2, 3)
        return [s for s in self.segments if self.t - s.t in ages]

    def _music_bpm(self, target: np.ndarray | BeatCue | None) -> float:
        """The tracked tempo of the window in bpm (0: unknown: no tracker, no beats, or tempo_target "tm",
        the paper's variant, which ignores the tracker)."""
        if self.cfg.tempo_target == "tm" or not isinstance(target, BeatCue):
            return 0.0
        return cue_bpm(target, self.rates)

    def _set_mask(self, s_m: np.ndarray, bpm: float, triple: float = 0.0, feats: np.ndarray | None = None) -> None:
        """The clips this step may take: the style setting's, under auto the family decided for this hop; in the
        ballroom family (auto or the family set) the genre the style heads decided, where they are loaded
        (``feats``: the window's style features, (1, F))."""
        self.family = self.auto.decide(s_m, bpm, triple, feats) if self.style.kind == AUTO else self._setting_family
        self._mask = self._style_mask(self.family)
        self.genre_now = None
        if self.genre is not None and self.family != BALLROOM:
            self.genre.reset()  # the genre is decided afresh when the music comes back to ballroom
        elif self.genre is not None and feats is not None:
            self._mask, self.genre_now = self.genre.restrict(self._mask, s_m[None], feats)

    def selection_cost(self, mel: np.ndarray, s_m: np.ndarray, beat_pred: float, bpm: float) -> np.ndarray:
        """(C,) the selection cost of every clip for one window: eq. (1) (style distance, beat count) plus
        the terms that transfer to any music: tempo (octave deviation of music / clip tempo: the warp
        rate's distance from 1x, 2x or 0.5x) and energy (music onset-energy percentile against the clip's
        motion-energy percentile). Clips the style setting does not allow cost inf."""
        ix, cfg = self.index, self.cfg
        cost = cfg.lambda_cs * np.linalg.norm(ix.style - s_m, axis=1) + cfg.lambda_b * np.abs(beat_pred - ix.mid_beats)
        if cfg.lambda_tempo > 0 and bpm > 0:
            cost = cost + cfg.lambda_tempo * octave_deviation(bpm, ix.tempo)
        if cfg.lambda_energy > 0 and self._music_energy_ref.size:
            e = float(percentile_of(window_energy(mel), self._music_energy_ref))
            cost = cost + cfg.lambda_energy * np.abs(e - self._energy_pct)
        return np.where(self._mask, cost, np.inf)

    def _insert(self, t: int, mel: np.ndarray, s_m: np.ndarray, beat_pred: float,
                target: np.ndarray | BeatCue | None, bpm: float = 0.0) -> Segment:
        ix = self.index
        dist = np.linalg.norm(ix.style - s_m, axis=1)
        allowed = np.flatnonzero(self._mask)
        k = min(self.k, allowed.shape[0])
        if self.cfg.variant == "random":
            assert self._rng is not None
            clips = self._rng.choice(allowed, size=k, replace=False)
        else:
            cost = self.selection_cost(mel, s_m, beat_pred, bpm)
            clips = select_top_k(cost, k, self.index.clip_perf, self.cfg.max_per_performance)
        if self.cfg.variant in ("no-retempo", "random"):
            pos = np.broadcast_to(self._mid, (k, self._mid.shape[0])).copy()
        else:
            if target is None or isinstance(target, BeatCue):
                q, _ = tempo_target(self.models.music_density(mel[None])[0], target, dist, self.cfg)
            else:
                q = np.asarray(target, np.float64)
            _, _, _, pos = warp_batch(q, ix.density[clips], self.cfg, ix.max_rate[clips])
        return Segment(t, clips, pos, ix.style[clips])

    def _frames(self, seg: Segment, k: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """Root-relative joints of candidates k (n,) at warped frames (n, f) -> (n, f, J, 3)."""
        p = seg.pos[k[:, None], frames]
        i0 = np.floor(p).astype(np.int64)
        i1 = np.minimum(i0 + 1, self.rates.clip_frames - 1)
        w = (p - i0)[..., None, None]
        c = seg.clips[k][:, None]
        ix = self.index
        return ix.joints_at(c, i0) * (1 - w) + ix.joints_at(c, i1) * w

    def _beat_masks(self, seg: Segment, k: np.ndarray, a: int) -> np.ndarray:
        """(n_k, 20) bool: which frames of node a of candidates k carry a (warped) source motion beat."""
        n = self.rates.motion_fps
        lo = a * n
        p = np.rint(seg.pos[k, lo: lo + n]).astype(np.int64)  # (n_k, 20)
        prev = np.rint(seg.pos[k, lo - 1]).astype(np.int64) if lo > 0 else p[:, 0] - 1
        edges = np.concatenate([prev[:, None], p], axis=1)
        cum = self.index.beat_cum[seg.clips[k][:, None], edges + 1]
        return np.diff(cum, axis=1) > 0

    def _node_beats(self, seg: Segment, k: np.ndarray, a: int) -> tuple[np.ndarray, np.ndarray]:
        """First and last beat frame (0..19) of node a of candidates k; 20 / -20 when the node has none."""
        n = self.rates.motion_fps
        is_beat = self._beat_masks(seg, k, a)
        idx = np.arange(n)
        return np.where(is_beat, idx, n).min(axis=1), np.where(is_beat, idx, -n).max(axis=1)

    def _choose(self, t: int, s_m: np.ndarray, fit: np.ndarray | None = None) -> Node:
        """The node for second t: the least cost over the active segments' candidates; ``fit`` (fps,) the beat-fit
        cost of a motion beat per frame of this second (beatfit.frame_fit; None: no such term)."""
        cfg, n = self.cfg, self.rates.motion_fps
        prev = self._prev
        best: tuple[float, Segment, int, int, float] | None = None
        best_any: tuple[float, Segment, int, int, float] | None = None
        n_cand = 0
        for seg in self.active_segments():
            a = t - seg.t
            ks = np.arange(seg.clips.shape[0])
            n_cand += ks.shape[0]
            first = self._frames(seg, ks, np.full((ks.shape[0], 1), a * n))[:, 0]  # (K, J, 3)
            cont = prev is not None and prev.seg is seg and prev.a == a - 1
            if prev is None:
                yaw = np.zeros(ks.shape[0])
                l_t = np.zeros(ks.shape[0])
            else:
                yaw = best_yaw(first, prev.last_local)
                if cont:
                    yaw[prev.k] = prev.yaw
                moved = yaw_rotate(first, yaw)
                l_t = np.linalg.norm((moved - prev.last_local).reshape(ks.shape[0], -1), axis=1)
            if cfg.variant == "motion-graph":
                cost = cfg.lambda_t * l_t
            else:
                l_s = np.linalg.norm(seg.style - s_m, axis=1)
                l_c = np.ones(ks.shape[0])
                if cont and prev is not None:
                    f, _ = self._node_beats(seg, ks[prev.k: prev.k + 1], a)
                    v = float(f[0] + n - prev.last_beat)
                    l_c[prev.k] = float(sigmoid(np.array((n - v) / 5.0)))
                cost = cfg.lambda_s * l_s + cfg.lambda_c * l_c + cfg.lambda_t * l_t
            share = self.recent.share(self.index.clip_perf[seg.clips])
            if cfg.variant != "motion-graph":
                cost = cost + cfg.lambda_repeat * share
                if cfg.lambda_still > 0:
                    speed = node_speed(self.index, seg.clips, seg.pos, a, n)
                    cost = cost + cfg.lambda_still * stillness(speed, self._slow[seg.clips])
                if fit is not None:  # the node's warped motion beats against the tracked beats (beatfit.py)
                    cost = cost + cfg.lambda_beat * (self._beat_masks(seg, ks, a) @ fit)
            if cfg.variant == "random":
                assert self._rng is not None
                cost = self._rng.random(ks.shape[0])
            cost = np.where(self._mask[seg.clips], cost, np.inf)  # a style change applies to older segments too
            if not np.isfinite(cost).any():
                continue
            k = int(np.argmin(cost))
            if best_any is None or cost[k] < best_any[0]:
                best_any = (float(cost[k]), seg, k, a, float(yaw[k]))
            fresh = np.where(share <= cfg.max_recent_share, cost, np.inf)  # a performance danced too long rests
            if np.isfinite(fresh).any():
                k = int(np.argmin(fresh))
                if best is None or fresh[k] < best[0]:
                    best = (float(fresh[k]), seg, k, a, float(yaw[k]))
        best = best or best_any  # every candidate's performance danced too long: the best of them all
        assert best is not None
        return self._emit(t, *best, n_cand)

    def _emit(self, t: int, cost: float, seg: Segment, k: int, a: int, yaw: float, n_cand: int) -> Node:
        n, prev = self.rates.motion_fps, self._prev
        kk = np.array([k])
        frames = a * n + np.arange(n)
        local = self._frames(seg, kk, frames[None])[0]  # (20, J, 3)
        p = seg.pos[k, frames]
        c = int(seg.clips[k])
        self.recent.add(int(self.index.clip_perf[c]))
        src_root = sample_frames(self.index.clip_root(c), p)
        src_root[:, 1] += sample_frames(self.index.clip_lift(c), p)  # every moment's lowest point on one floor
        # the step into the node's first frame follows the warp: from the segment's previous frame (its height
        # is not used: only the root's horizontal steps)
        prev_p = seg.pos[k, a * n - 1] if a > 0 else p[0] - (p[1] - p[0])
        before = sample_frames(self.index.clip_root(c), np.array([max(prev_p, 0.0)]))[0]
        cont = prev is not None and prev.seg is seg and prev.a == a - 1 and prev.k == k
        mask = self._beat_masks(seg, kk, a)[0]
        beats = np.flatnonzero(mask)
        local, root, last = self._place(local, src_root, before, yaw, cont, seg, k, a, beats)
        return Node(t, local + root[:, None, :], local, root, beats, c, seg.t, a, cost, n_cand, p.copy())

    def idle_step(self) -> Node:
        """The node for the next second as calm standing motion (engine.choreography.idle), not dance: no music
        window is needed. The Dynamic Graph is emptied (the dance starts over from its next step, as a
        stream does) and ``auto`` forgets its family (the next music may be another style); the join to and
        from the dance is inertialized like any node join."""
        if self.idle is None:
            raise RuntimeError("this engine's clip index has no idle motion")
        t, n, prev = self.t, self.rates.motion_fps, self._prev
        self.segments.clear()
        self.recent.tick()  # the variety memory is in seconds: it fades through the idle too
        if prev is not None and prev.seg is not None:
            self._forget_style()
            self.family = None
        player = self.idle
        play = player.play
        cont = prev is not None and prev.seg is None and play is not None
        moving = cont and player.due_to_move()  # from one idle stretch to another: a slower blend than a join
        if not cont or moving:
            play, cont = self._idle_entry(play), False
        assert play is not None
        x, after = player.positions(play, n)
        ix = player.index
        local = sample_frames(ix.joints, x[1:])
        src_root = sample_frames(ix.root, x[1:])
        before = sample_frames(ix.root, x[:1])[0]
        if cont:
            assert prev is not None
            yaw = prev.yaw
        else:
            yaw = float(best_yaw(local[0], prev.last_local)) if prev is not None else 0.0
        player.play = after
        local, root, _ = self._place(local, src_root, before, yaw, cont, None, -1, -1, np.zeros(0, np.int64), 1.0,
                                     self._idle_move if moving else None)
        self.t += 1
        return Node(t, local + root[:, None, :], local, root, np.zeros(0, np.int64), -1, t, 0, 0.0, ix.n_spans,
                    x[1:].copy(), mode=IDLE)

    def _idle_entry(self, current: IdlePlay | None) -> IdlePlay:
        """Where the idle starts (or moves to): the stretch end whose first pose, turned to face as the last
        frame streamed does, is nearest to it, among those not played lately (``IdlePlayer.entries``)."""
        assert self.idle is not None
        entries = self.idle.entries(current) or self.idle.entries(None)
        prev = self._prev
        if prev is None:
            return entries[0]
        ix = self.idle.index
        first = np.stack([ix.joints[ix.spans[e.span, 0] if e.psi == 0.0 else ix.spans[e.span, 1] - 1]
                          for e in entries]).astype(np.float64)
        moved = yaw_rotate(first, best_yaw(first, prev.last_local))
        cost = np.linalg.norm((moved - prev.last_local).reshape(len(entries), -1), axis=1)
        return entries[int(np.argmin(cost))]

    def _place(self, local: np.ndarray, src_root: np.ndarray, before: np.ndarray, yaw: float, cont: bool,
               seg: Segment | None, k: int, a: int, beats: np.ndarray, leak: float | None = None,
               inertia: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, int]:
        """Put one second of source motion in the world: local (n, J, 3) root-relative and src_root (n, 3) with
        the source root just before (``before`` (3,)), turned by ``yaw``; unless it continues the last node
        (``cont``) inertialized from where that one's motion would go next; the root integrated with its leak to
        the origin (``leak`` per frame; None: the dance's, from root_tau_s; the idle stands where it is, 1: a
        root pulled back without steps would skate); ``inertia``: the (h0, h1) decay of the join (None: the node
        joins' inertia_s). Remembers it as the last node (``seg``, ``k``, ``a``, ``beats``: what it was). Returns
        (local (n, J, 3), root (n, 3), last beat frame or -n)."""
        n, prev = self.rates.motion_fps, self._prev
        vel = np.diff(np.concatenate([before[None], src_root]), axis=0)  # (n, 3)
        rot = yaw_matrix(np.array(yaw))
        local = local @ rot.T
        vel = vel @ rot.T
        height = src_root[:, 1].copy()
        if prev is not None and not cont:
            src_low = np.minimum(height + local[:, :, 1].min(axis=1), 0.0)  # how far below the floor the source goes
            # inertialization: the new motion turned, bone by bone, to start where the old motion would go next
            # (its last frame plus its last step), the turn decaying to none, with its rate, over inertia_s
            # (engine.choreography.blend: no bone stretches, so the rig's pose is the blended one)
            h0, h1 = self._inertia if inertia is None else inertia
            local = bone_inertialization(local, prev.last_local, prev.local_vel, self._parents, h0, h1, self._order)
            height = height + inertial_offset(np.array(prev.last_height + prev.height_vel - height[0]),
                                              np.array(prev.height_vel - (height[1] - height[0])), h0, h1)
            vel[:, [0, 2]] += h0[:, None] * (prev.root_vel[[0, 2]] - vel[0, [0, 2]])
            prev_low = prev.last_height + float(prev.last_local[:, 1].min())  # the old motion's lowest joint
            height = height + floor_lift(height + local[:, :, 1].min(axis=1), src_low, prev_low, h0)
        root = np.empty((n, 3))
        pos = self._root_pos.copy()
        keep = self._leak if leak is None else leak
        for i in range(n):
            pos[[0, 2]] = pos[[0, 2]] * keep + vel[i, [0, 2]]
            pos[1] = height[i]
            root[i] = pos
        self._root_pos = pos
        last = int(beats[-1]) if beats.size else -n
        self._prev = _Chosen(seg, k, a, yaw, local[-1].copy(), last, vel[-1].copy(), float(height[-1]),
                             local[-1] - local[-2], float(height[-1] - height[-2]))
        return local, root, last
