"""Cleaning recorded motion at import: one floor at y = 0, short glitches repaired, long ones marked.

Every importer (Dance with Melody, AIST++, BVH) ends with :func:`clean_performance`, so every
library holds motion on one floor and no motion a body cannot make.

**Glitches.** A joint (in world space) that moves faster than ``joint_speed_max`` (7.5 m/s: 0.3 m
in one 25-fps frame; ``distal_speed_max``, 14 m/s, for wrists, hands, ankles, heels and toes, which
street dance whips and kicks faster: in AIST++ 1 % of hand frames pass 8 m/s, 0.01 % pass 14 m/s) or
a root faster than ``root_speed_max`` (4 m/s) between two frames is impossible for a dancer. Such steps
closer together than ``max_repair_s`` form one glitch, steps
a..b. A glitch is mended, its frames replaced by the straight line from frame a to frame b + 1, when
it is a short excursion (b + 1 - a <= ``max_repair_s``, the line within the limit) of a point that
left the body: a bone from or to the joint is stretched in it (length off its median by more than
``bone_stretch`` of it and ``bone_stretch_m``), as when a marker is lost or swapped. The root has
no bones; its short excursions are always mended. Anything else is left as recorded and its frames
marked bad, and the library leaves out every clip that holds one: a teleport, a sustained burst
of impossible speed, a joint glitch where the root itself is impossible, and fast motion with the
bones intact, which no interpolation can make slower without inventing motion. The last is what
Dance with Melody has: DANCE_T_5 (the only tango) has 287 over-fast frames at 20 fps in bursts all
through the take, its limbs moving whole (0.7 m per frame kicks, the root at 4.5 m/s), and DANCE_C_4
and DANCE_R_8 one arm or foot swing each just over the limit.

**Per family** (``CleanConfig`` per style family, chosen by the library build): ballroom dance whips its
limbs less than street dance does. In the Dance with Melody recordings on the canonical rig, the distal
joints' 99.999th percentile speed is 10.1 m/s without the one tango, whose kicks pass 10 m/s in 0.6 % of
its frames (up to 15.5 m/s); AIST++'s is 14.7 m/s. So ballroom's ``distal_speed_max`` is 10 m/s, street's
14 m/s, and a retargeted performance is checked again on the canonical rig (``too_fast``: its limbs are
not the dancer's, so a limit met on the recording may be passed on the rig).

**Floor.** Recordings put the floor at different heights (the lowest joint's 5th percentile
ranges -0.08..+0.08 m between Dance with Melody performances) and it drifts within one (DANCE_W_31's
feet rise 0.5 m over its 65 s). The floor is taken from foot contacts: the lowest joint of each frame
is in contact when it is nearly still (central-difference speed below ``contact_speed``); the floor
at the centre of each ``floor_window_s`` window (one per second) is the median height of the contact
frames in it (a median, so neither noisy feet below the floor nor lifted feet above it pull it),
windows with too few contacts take the line between their neighbours, and the per-frame floor is
the piecewise-linear curve through those medians, which is subtracted from the root height. Windows
of several seconds keep every real vertical motion (jumps, dips: the feet leave the floor or stay on
it) and remove only the slow drift.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class CleanConfig:
    """Limits of plausible motion and the floor estimate (speeds in m/s, times in seconds)."""

    joint_speed_max: float = 7.5  # 0.3 m in one 25-fps frame
    distal_speed_max: float = 14.0  # wrists, hands, ankles, feet: joints 3 or more bones from the root
    root_speed_max: float = 4.0
    max_repair_s: float = 0.25  # glitches up to this long are interpolated
    bone_stretch: float = 0.2  # a bone is stretched when its length is off its median by this share
    bone_stretch_m: float = 0.05  # ... and by at least this many metres
    floor_window_s: float = 4.0
    contact_speed: float = 0.5  # the lowest joint is on the floor when slower than this
    min_contact_s: float = 0.5  # contact time a floor window needs for its own estimate

    def __post_init__(self) -> None:
        if min(self.joint_speed_max, self.root_speed_max, self.floor_window_s, self.contact_speed) <= 0:
            raise InputError(f"CleanConfig: speeds and the floor window must be positive, got {self}")
        if min(self.max_repair_s, self.min_contact_s, self.bone_stretch, self.bone_stretch_m) < 0:
            raise InputError(f"CleanConfig: repair time, contact time and bone stretch must be >= 0, got {self}")


DEFAULT_CLEAN = CleanConfig()


@dataclass(frozen=True)
class CleanReport:
    """What cleaning did to one performance (frames at the performance's own rate).

    floor_offset_m: mean floor height subtracted from the root (metres; the floor curve ranged
    floor_min_m..floor_max_m); frames_repaired: frames where a joint or the root was interpolated;
    bad_spans: [start, end) frame spans of impossible motion left as recorded; clips_left_out: clips
    the library did not cut because they contain a bad frame (set by the library build).
    """

    floor_offset_m: float
    floor_min_m: float
    floor_max_m: float
    frames_repaired: int
    bad_spans: tuple[tuple[int, int], ...] = ()
    clips_left_out: int = 0
    contact_share: float = field(default=float("nan"))

    @property
    def bad_frames(self) -> int:
        return int(sum(b - a for a, b in self.bad_spans))

    def bad_mask(self, n_frames: int) -> np.ndarray:
        """(n_frames,) bool, True on the frames of the bad spans."""
        m = np.zeros(n_frames, bool)
        for a, b in self.bad_spans:
            m[max(a, 0): min(b, n_frames)] = True
        return m

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["bad_spans"] = [list(s) for s in self.bad_spans]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CleanReport:
        return cls(floor_offset_m=float(d["floor_offset_m"]), floor_min_m=float(d["floor_min_m"]),
                   floor_max_m=float(d["floor_max_m"]), frames_repaired=int(d["frames_repaired"]),
                   bad_spans=tuple((int(a), int(b)) for a, b in d.get("bad_spans", [])),
                   clips_left_out=int(d.get("clips_left_out", 0)),
                   contact_share=float(d.get("contact_share", float("nan"))))


def _runs(idx: np.ndarray, gap: int) -> list[tuple[int, int]]:
    """Sorted indices -> [(first, last)] runs whose consecutive members are at most ``gap`` apart."""
    if idx.size == 0:
        return []
    cut = np.flatnonzero(np.diff(idx) > gap)
    starts = np.concatenate([[0], cut + 1])
    ends = np.concatenate([cut, [idx.size - 1]])
    return [(int(idx[s]), int(idx[e])) for s, e in zip(starts, ends, strict=True)]


def repair_track(x: np.ndarray, limit: float, max_span: int, frozen: np.ndarray | None = None,
                 mendable: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Repair one (T, 3) trajectory whose steps must stay within ``limit`` (metres per frame).

    Steps over the limit (step i goes from frame i to i + 1) closer than ``max_span`` frames form one
    glitch, steps a..b. Frames a+1..b are replaced by the straight line from frame a to frame b + 1
    when there is such a frame (b > a), b + 1 - a <= max_span, the line stays within the limit, no
    frame a..b+1 is ``frozen`` ((T,) bool: known to be impossible already, e.g. where the root
    teleports) and, if ``mendable`` ((T,) bool) is given, one of the replaced frames is mendable.
    Any other glitch is left as it is. Returns (repaired copy, (T,) bool frames replaced, (T,) bool
    frames of the glitches left as they are: a..b+1).
    """
    x = np.array(x, dtype=np.float64, copy=True)
    n = x.shape[0]
    fixed = np.zeros(n, bool)
    bad = np.zeros(n, bool)
    if n < 2:
        return x, fixed, bad
    over = np.flatnonzero(np.linalg.norm(np.diff(x, axis=0), axis=-1) > limit)
    for a, b in _runs(over, max_span):
        span = b + 1 - a
        ok = (b > a and span <= max_span and np.linalg.norm(x[b + 1] - x[a]) / span <= limit
              and (frozen is None or not frozen[a: b + 2].any())
              and (mendable is None or bool(mendable[a + 1: b + 1].any())))
        if ok:
            w = (np.arange(1, span) / span)[:, None]
            x[a + 1: b + 1] = x[a] * (1 - w) + x[b + 1] * w
            fixed[a + 1: b + 1] = True
        else:
            bad[a: b + 2] = True
    return x, fixed, bad


def stretched_bones(world: np.ndarray, parents: Sequence[int], cfg: CleanConfig = DEFAULT_CLEAN) -> np.ndarray:
    """(T, J) bool: joints with a stretched bone (to their parent or a child) in each frame.

    world: (T, J, 3) metres; parents: (J,) parent index per joint, -1 for the root. A bone is
    stretched when its length is off its median over the take by more than ``bone_stretch`` of the
    median and more than ``bone_stretch_m``.
    """
    par = np.asarray(parents, np.int64)
    out = np.zeros(world.shape[:2], bool)
    kids = np.flatnonzero(par >= 0)
    if kids.size == 0 or world.shape[0] == 0:
        return out
    length = np.linalg.norm(world[:, kids] - world[:, par[kids]], axis=-1)  # (T, B)
    med = np.median(length, axis=0)
    bad = np.abs(length - med) > np.maximum(cfg.bone_stretch * med, cfg.bone_stretch_m)
    out[:, kids] |= bad
    np.logical_or.at(out.T, par[kids], bad.T)  # a bone stretched is stretched at both ends
    return out


DISTAL_DEPTH = 3


def joint_depths(parents: Sequence[int]) -> np.ndarray:
    """(J,) the number of bones between each joint and the root."""
    out = np.zeros(len(parents), np.int64)
    for j in range(len(parents)):
        k = j
        while parents[k] >= 0:
            k = parents[k]
            out[j] += 1
    return out


def repair_glitches(joints: np.ndarray, root: np.ndarray, fps: float, cfg: CleanConfig = DEFAULT_CLEAN,
                    parents: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Repair short glitches of the root, then of every joint in world space (see the module notes).

    joints: (T, J, 3) metres root-relative; root: (T, 3) metres; parents: the skeleton's parent
    indices, so that only a joint that left its bones is mended (None: any short excursion is).
    Returns (joints, root, repaired (T,) bool, bad (T,) bool): copies with the short glitches
    replaced, the frames changed, and the frames of impossible motion left as recorded.
    """
    span = max(2, int(round(cfg.max_repair_s * fps)))
    root2, fixed, bad = repair_track(root, cfg.root_speed_max / fps, span)
    root_bad = bad.copy()  # where the root is impossible the joints are not mended either
    world = np.asarray(joints, np.float64) + root2[:, None, :]
    stretched = stretched_bones(world, parents, cfg) if parents is not None else None
    depth = joint_depths(parents) if parents is not None else np.zeros(world.shape[1], np.int64)
    for j in range(world.shape[1]):
        limit = cfg.distal_speed_max if depth[j] >= DISTAL_DEPTH else cfg.joint_speed_max
        world[:, j], f, b = repair_track(world[:, j], limit / fps, span, frozen=root_bad,
                                         mendable=None if stretched is None else stretched[:, j])
        fixed |= f
        bad |= b
    return world - root2[:, None, :], root2, fixed, bad


def too_fast(world: np.ndarray, fps: float, cfg: CleanConfig = DEFAULT_CLEAN,
             parents: Sequence[int] | None = None) -> np.ndarray:
    """(T,) bool: the frames at either end of a step where some joint moves faster than its limit
    (``distal_speed_max`` for joints DISTAL_DEPTH or more bones from the root, else ``joint_speed_max``),
    nothing repaired: the check a retargeted motion gets again (its limbs are not the recorded ones)."""
    w = np.asarray(world, np.float64)
    out = np.zeros(w.shape[0], bool)
    if w.shape[0] < 2:
        return out
    depth = joint_depths(parents) if parents is not None else np.zeros(w.shape[1], np.int64)
    limit = np.where(depth >= DISTAL_DEPTH, cfg.distal_speed_max, cfg.joint_speed_max) / fps
    over = (np.linalg.norm(np.diff(w, axis=0), axis=-1) > limit[None]).any(axis=1)
    out[:-1] |= over
    out[1:] |= over
    return out


def spans_of(mask: np.ndarray) -> tuple[tuple[int, int], ...]:
    """[start, end) runs of the True frames of ``mask`` (T,)."""
    idx = np.flatnonzero(mask)
    return tuple((a, b + 1) for a, b in _runs(idx, 1)) if idx.size else ()


def floor_curve(world: np.ndarray, fps: float, cfg: CleanConfig = DEFAULT_CLEAN,
                exclude: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """The floor height under every frame from foot contacts (see the module notes).

    world: (T, J, 3) metres, y up; exclude: (T,) bool frames not to use as contacts (glitches).
    Returns ((T,) floor heights in metres, share of frames in contact). A motion with no contact
    window at all (never still) takes the 10th percentile of its lowest joint as one flat floor.
    """
    w = np.asarray(world, np.float64)
    if w.ndim != 3 or w.shape[2] != 3:
        raise InputError(f"floor_curve: expected (T, J, 3), got shape {w.shape}")
    n = w.shape[0]
    if n == 0:
        return np.zeros(0), float("nan")
    low_j = np.argmin(w[:, :, 1], axis=1)
    h = w[np.arange(n), low_j, 1]
    if n >= 3:
        nxt, prv = np.minimum(np.arange(n) + 1, n - 1), np.maximum(np.arange(n) - 1, 0)
        d = w[nxt, low_j] - w[prv, low_j]
        speed = np.linalg.norm(d, axis=1) * fps / np.maximum(nxt - prv, 1)
        contact = speed < cfg.contact_speed
    else:
        contact = np.ones(n, bool)
    if exclude is not None:
        contact &= ~np.asarray(exclude, bool)
    step = max(1, int(round(fps)))
    half = max(1, int(round(cfg.floor_window_s * fps / 2)))
    need = max(1, int(round(cfg.min_contact_s * fps)))
    centres = np.arange(0, n, step)
    heights = np.full(centres.shape[0], np.nan)
    for i, c in enumerate(centres):
        lo, hi = max(0, c - half), min(n, c + half + 1)
        sel = contact[lo:hi]
        if sel.sum() >= need:
            heights[i] = np.median(h[lo:hi][sel])
    ok = np.isfinite(heights)
    if not ok.any():
        return np.full(n, float(np.percentile(h, 10))), float(contact.mean())
    floor = np.interp(np.arange(n), centres[ok], heights[ok])
    return floor, float(contact.mean())


def clean_motion(joints: np.ndarray, root: np.ndarray, fps: float, cfg: CleanConfig = DEFAULT_CLEAN,
                 parents: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray, CleanReport]:
    """Repair glitches, then put the floor at y = 0 (the floor curve subtracted from the root height).

    joints: (T, J, 3) metres root-relative; root: (T, 3) metres, y up; parents: see
    :func:`repair_glitches`. Returns (joints float64, root float64, CleanReport).
    """
    j, r, fixed, bad = repair_glitches(joints, root, fps, cfg, parents)
    floor, contact = floor_curve(j + r[:, None, :], fps, cfg, exclude=bad)
    r = r.copy()
    r[:, 1] -= floor
    spans = spans_of(bad)
    report = CleanReport(floor_offset_m=float(floor.mean()) if floor.size else 0.0,
                         floor_min_m=float(floor.min()) if floor.size else 0.0,
                         floor_max_m=float(floor.max()) if floor.size else 0.0,
                         frames_repaired=int(fixed.sum()), bad_spans=spans, contact_share=contact)
    return j, r, report
