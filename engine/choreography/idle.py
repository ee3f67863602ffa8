"""The idle: calm standing stretches of the library's recorded motion, found at build, played when no music plays.

A stretch is a run of frames where the dancer stands (pelvis at standing height, head over it, both feet
on the floor, the wrists below the shoulders) and moves little (mean joint speed over a second below
``IdleConfig.max_speed``): the waiting at the starts and ends of takes and the held moments between moves.
The idle plays them slower than recorded, back and forth on a cosine (so each pass eases out and in,
like a breath), and moves to another stretch every few seconds; the Choreographer joins it to the dance
with the same inertialization as any node join.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..motion.ground import ground_lift, lowest_heights
from ..motion.skeleton import Skeleton

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class IdleConfig:
    """How idle stretches are found (at library build) and played (in the engine)."""

    max_speed: float = 0.3  # m/s: the mean joint speed over a second, at most
    min_seconds: float = 1.0  # a stretch is at least this long (after trimming)
    trim_seconds: float = 0.15  # taken off both ends of a run (the start and end of the moves around it)
    foot_height: float = 0.12  # m: both feet this close to the floor (the lower of heel and toe)
    wrist_below_shoulder: float = 0.20  # m: both wrists this far below their shoulder (arms down) ...
    wrist_reach: float = 0.35  # m: ... and at most this far from the shoulders' midpoint horizontally (near the body)
    stand_ratio: float = 0.8  # pelvis and head this share of their standing height above the floor and pelvis
    rate: float = 0.4  # the idle plays its stretches at this share of their recorded speed (on average)
    smooth_frames: float = 1.5  # Gaussian smoothing (frames, std) of the stretches: the capture's jitter, not motion
    mirror: bool = True  # each stretch is also played mirrored (left and right swapped): twice the material
    visit_seconds: float = 5.0  # after this long on one stretch the idle moves to another at a pass end ...
    move_seconds: float = 1.0  # ... blending into it over this long (a join to or from the dance: inertia_s)
    fallback_stretches: int = 8  # a library without standing stretches idles on its calmest 2-s windows

    def __post_init__(self) -> None:
        if not (self.max_speed > 0 and self.min_seconds > 0 and 0 < self.rate <= 1 and self.visit_seconds > 0
                and 0 <= self.move_seconds <= 1
                and self.trim_seconds >= 0 and self.fallback_stretches >= 1):
            raise ConfigError("idle settings: max_speed, min_seconds, visit_seconds > 0, rate in (0, 1], "
                              "move_seconds in [0, 1], trim_seconds >= 0, fallback_stretches >= 1")


DEFAULT_IDLE = IdleConfig()


def joint_speed(world: np.ndarray, fps: int) -> np.ndarray:
    """(T,) mean joint speed (m/s) of world positions (T, J, 3) metres; frame 0 takes frame 1's."""
    if world.shape[0] < 2:
        return np.zeros(world.shape[0])
    sp = np.linalg.norm(np.diff(world.astype(np.float64), axis=0), axis=2).mean(axis=1) * fps
    return np.concatenate([sp[:1], sp])


def _moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Centred running mean over ``n`` frames (shorter at the ends)."""
    if x.shape[0] == 0:
        return x
    c = np.concatenate([[0.0], np.cumsum(x, dtype=np.float64)])
    i = np.arange(x.shape[0])
    lo = np.maximum(0, i - n // 2)
    hi = np.minimum(x.shape[0], i - n // 2 + n)
    return (c[hi] - c[lo]) / (hi - lo)


def standing(world: np.ndarray, skeleton: Skeleton, cfg: IdleConfig = DEFAULT_IDLE) -> np.ndarray:
    """(T,) bool: frames where the figure stands upright, both feet down, arms lowered (joints found by the
    canonical names; a check whose joints the skeleton lacks is skipped). world (T, J, 3) metres, y up."""
    names = skeleton.joint_names
    ok = np.ones(world.shape[0], bool)
    if world.shape[0] == 0:
        return ok
    y = world[..., 1]
    floor = float(np.percentile(y.min(axis=1), 5))

    def col(name: str) -> np.ndarray | None:
        return y[:, names.index(name)] - floor if name in names else None

    pelvis = y[:, skeleton.root] - floor
    ok &= pelvis > cfg.stand_ratio * float(np.percentile(pelvis, 90))
    for head in ("head_a", "head_b"):
        h = col(head)
        if h is not None:
            rise = h - pelvis
            ok &= rise > cfg.stand_ratio * float(np.percentile(rise, 90))
    sh = [names.index(f"{s}_shoulder") for s in ("left", "right") if f"{s}_shoulder" in names]
    mid = world[:, sh, :].mean(axis=1) if len(sh) == 2 else None
    for side in ("left", "right"):
        wrist, shoulder = col(f"{side}_wrist"), col(f"{side}_shoulder")
        if wrist is not None and shoulder is not None:
            ok &= wrist < shoulder - cfg.wrist_below_shoulder
            if mid is not None:
                off = world[:, names.index(f"{side}_wrist"), :] - mid
                ok &= np.hypot(off[:, 0], off[:, 2]) < cfg.wrist_reach
        feet = [c for c in (col(f"{side}_heel"), col(f"{side}_toe"), col(f"{side}_ankle")) if c is not None]
        if feet:
            ok &= np.min(np.stack(feet), axis=0) < cfg.foot_height
    return ok


def find_idle_spans(world: np.ndarray, skeleton: Skeleton, fps: int, cfg: IdleConfig = DEFAULT_IDLE,
                    bad: np.ndarray | None = None) -> np.ndarray:
    """(S, 2) int64 [start, end) frames of the calm standing stretches of one performance (world (T, J, 3)
    metres, y up; ``bad``: (T,) frames cleaning marked as impossible motion, never part of a stretch)."""
    n = world.shape[0]
    if n < 2:
        return np.zeros((0, 2), np.int64)
    calm = _moving_mean(joint_speed(world, fps), fps) < cfg.max_speed
    up = _moving_mean(standing(world, skeleton, cfg).astype(np.float64), fps) > 0.999
    ok = calm & up
    if bad is not None:
        ok &= ~np.asarray(bad[:n], bool)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
    trim = int(round(cfg.trim_seconds * fps))
    need = int(round(cfg.min_seconds * fps))
    spans = [(a + trim, b - trim) for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a - 2 * trim >= need]
    return np.array(spans, np.int64).reshape(-1, 2)


def calmest_windows(worlds: Sequence[np.ndarray], fps: int, n: int, seconds: float = 2.0) -> list[tuple[int, int, int]]:
    """The ``n`` calmest ``seconds``-long windows, at most one per performance: (performance, start, end)."""
    w = int(round(seconds * fps))
    best = []
    for p, world in enumerate(worlds):
        if world.shape[0] <= w:
            continue
        c = np.concatenate([[0.0], np.cumsum(joint_speed(world, fps))])
        mean = (c[w:] - c[:-w]) / w
        s = int(np.argmin(mean))
        best.append((float(mean[s]), p, s, s + w))
    best.sort()
    return [(p, a, b) for _, p, a, b in best[:n]]


@dataclass
class IdleIndex:
    """Every idle stretch's frames, concatenated: joints (N, J, 3) float32 root-relative metres, root (N, 3)
    float32 metres, spans (S, 2) [start, end) into them, perf (S,) the performance each came from."""

    joints: np.ndarray
    root: np.ndarray
    spans: np.ndarray
    perf: np.ndarray

    @property
    def n_spans(self) -> int:
        return int(self.spans.shape[0])

    @staticmethod
    def gather(joints: Sequence[np.ndarray], root: Sequence[np.ndarray], spans: np.ndarray, fps: int,
               skeleton: Skeleton | None = None, cfg: IdleConfig = DEFAULT_IDLE) -> IdleIndex:
        """The stretches ``spans`` (S, 3) [performance, start, end) of the performances' joints and root, and
        (``cfg.mirror``, with a ``skeleton`` whose joints pair up as left_* and right_*) each mirrored; a library
        without any idles on its calmest windows (``IdleConfig.fallback_stretches``, logged)."""
        rows = [(int(p), int(a), int(b)) for p, a, b in np.asarray(spans, np.int64).reshape(-1, 3) if b - a >= 2]
        if not rows:
            worlds = [j + r[:, None, :] for j, r in zip(joints, root, strict=True)]
            rows = calmest_windows(worlds, fps, cfg.fallback_stretches)
            log.info("the library has no calm standing stretch: idling on its %d calmest 2-s windows", len(rows))
        if not rows:
            raise ConfigError("the library has no motion to idle on")
        sm = cfg.smooth_frames
        lifted = {p: _lifted(joints[p], root[p], fps) for p in {p for p, _, _ in rows}}
        js = [_smooth(np.asarray(joints[p][a:b], np.float32), sm) for p, a, b in rows]
        rs = [_smooth(lifted[p][a:b], sm) for p, a, b in rows]
        swap = mirror_order(skeleton) if skeleton is not None and cfg.mirror else None
        if swap is not None:
            flip = np.array([-1.0, 1.0, 1.0], np.float32)
            js += [j[:, swap] * flip for j in js]
            rs += [r * flip for r in rs]
            rows += rows
        ends = np.cumsum([j.shape[0] for j in js])
        out = np.stack([ends - [j.shape[0] for j in js], ends], axis=1).astype(np.int64)
        return IdleIndex(np.concatenate(js), np.concatenate(rs), out, np.array([p for p, _, _ in rows], np.int64))


def _lifted(joints: np.ndarray, root: np.ndarray, fps: int) -> np.ndarray:
    """(T, 3) float32 a performance's root with its ground lift (engine.motion.ground) added to the height, as the
    dance's frames get theirs (ClipIndex.frame_lift): the idle stands on the dance's floor."""
    r = np.array(root, np.float32)
    r[:, 1] += ground_lift(lowest_heights(joints, r[:, 1]), fps)
    return r


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """x (T, ...) smoothed along time by a Gaussian of ``sigma`` frames (ends held), float32."""
    if sigma <= 0 or x.shape[0] < 2:
        return x.astype(np.float32)
    from scipy.ndimage import gaussian_filter1d

    return gaussian_filter1d(x.astype(np.float64), sigma, axis=0, mode="nearest").astype(np.float32)


def mirror_order(skeleton: Skeleton) -> np.ndarray | None:
    """(J,) the joint each joint becomes when the figure is mirrored (x -> -x: left_* and right_* swapped), or
    None when some left_* or right_* joint has no partner."""
    names = skeleton.joint_names
    order = []
    for n in names:
        other = ("right_" + n[5:]) if n.startswith("left_") else ("left_" + n[6:]) if n.startswith("right_") else n
        if other not in names:
            return None
        order.append(names.index(other))
    return np.array(order, np.int64)


@dataclass(frozen=True)
class IdlePlay:
    """Where the idle is: stretch ``span``, phase ``psi`` (source frame start + (L - 1)(1 - cos(pi psi)) / 2,
    so psi 0 -> 1 plays it forward and 1 -> 2 back), output frames spent on it, the stretches played before."""

    span: int
    psi: float
    frames: int = 0
    recent: tuple[int, ...] = ()


class IdlePlayer:
    """Source positions for the idle's nodes, one second at a time (pure and deterministic)."""

    def __init__(self, index: IdleIndex, fps: int, cfg: IdleConfig = DEFAULT_IDLE) -> None:
        self.index, self.fps, self.cfg = index, fps, cfg
        self.play: IdlePlay | None = None

    def reset(self) -> None:
        self.play = None

    def _length(self, span: int) -> int:
        a, b = self.index.spans[span]
        return int(b - a)

    def positions(self, play: IdlePlay, n: int) -> tuple[np.ndarray, IdlePlay]:
        """(n + 1,) fractional frames into the idle arrays for the frame before and the ``n`` frames of a node
        from ``play``, and where the idle is after them."""
        a = int(self.index.spans[play.span, 0])
        length = self._length(play.span)
        d = self.cfg.rate / max(length - 1, 1)
        psi = play.psi + d * np.arange(-1, n + 1)
        x = a + (length - 1) * (1.0 - np.cos(np.pi * psi[:-1])) / 2.0
        return x, IdlePlay(play.span, float(psi[-1]) % 2.0, play.frames + n, play.recent)

    def entries(self, current: IdlePlay | None) -> list[IdlePlay]:
        """Where the idle may move to from ``current``: each stretch at its first and its last frame (moving either
        way), except the one playing and the half of the others played most recently (so it goes round them
        all)."""
        n = self.index.n_spans
        recent = (current.recent + (current.span,)) if current is not None else ()
        recent = recent[-max(1, n // 2):] if n > 1 else ()
        return [IdlePlay(s, psi, 0, recent) for s in range(n) if s not in recent for psi in (0.0, 1.0)]

    def due_to_move(self) -> bool:
        """Whether the idle should move to another stretch now: it spent ``visit_seconds`` on this one and the
        pass is near its end (the source moves at under half its peak speed)."""
        p = self.play
        if p is None:
            return True
        if self.index.n_spans < 2 or p.frames < self.cfg.visit_seconds * self.fps:
            return False
        return abs(math.sin(math.pi * p.psi)) < 0.5
