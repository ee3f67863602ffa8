"""Metrics that see a dance's character: played speed, stop-and-go, floor, foot skating, jumps, beat RMS."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..motion.skeleton import Skeleton
from .metrics import _beat_times, per_frame_motion

SLOW_RATE = 0.55
"""A frame is played at half speed (or slower) when its source step is at most this many source frames."""
FAST_RATE = 1.9
"""A frame is played at double speed (or faster) when its source step is at least this many source frames."""


# ---------------------------------------------------------------------------------------------
# The time map: how fast the source motion is played
# ---------------------------------------------------------------------------------------------

def time_map_steps(source_pos: np.ndarray, continuous: np.ndarray | Sequence[bool],
                   n_frames: int | None = None) -> np.ndarray:
    """Source frames advanced per output frame, from the time map of a dance's nodes.

    source_pos: (N, F) fractional source (clip) frame played at each of the F output frames of each
    of N consecutive nodes; continuous: (N,) bool, True where node i plays on the same warped
    candidate as node i - 1 (same segment, same clip, the next of its four nodes), so the step into
    its first frame is ``source_pos[i, 0] - source_pos[i - 1, -1]``. At any other node boundary the
    clip changes and there is no source step: those output frames are left out. n_frames: count only
    steps into output frames ``< n_frames`` (a dance cut before its last node ends). Returns (S,)
    float64 steps: 1.0 is the source's own speed (clip and output share one frame rate), 0.5 half
    speed, 2.0 double; S = N (F - 1) + (continuous boundaries) at most.
    """
    pos = np.asarray(source_pos, dtype=np.float64)
    if pos.ndim != 2:
        raise InputError(f"time_map_steps: expected (N, F) source positions, got shape {pos.shape}")
    cont = np.asarray(continuous, dtype=bool).reshape(-1)
    n, f = pos.shape
    if cont.shape[0] != n:
        raise InputError(f"time_map_steps: {cont.shape[0]} continuity flags for {n} nodes")
    flat = pos.reshape(-1)
    total = flat.shape[0] if n_frames is None else min(int(n_frames), flat.shape[0])
    if total < 2:
        return np.zeros(0)
    frame = np.arange(1, total)  # step from frame - 1 into frame
    valid = (frame % f != 0) | cont[frame // f]
    return np.diff(flat[:total])[valid]


def rate_shares(steps: np.ndarray, slow: float = SLOW_RATE, fast: float = FAST_RATE) -> tuple[float, float]:
    """(share of steps <= slow, share of steps >= fast) of (S,) source steps; ``nan`` for no steps.

    Both bounds are inclusive up to 1e-9 source frames, so a map built at exactly 0.55 counts as slow
    despite the rounding of its positions."""
    s = np.asarray(steps, dtype=np.float64).reshape(-1)
    if s.size == 0:
        return float("nan"), float("nan")
    return float(np.mean(s <= slow + 1e-9)), float(np.mean(s >= fast - 1e-9))


# ---------------------------------------------------------------------------------------------
# Speed of the body
# ---------------------------------------------------------------------------------------------

def root_relative_speed(world: np.ndarray, root: int, fps: float) -> np.ndarray:
    """Mean speed of the joints relative to the root, per frame step.

    world: (T, J, 3) metres. The root-relative positions ``world - world[:, root]`` are
    differenced between consecutive frames (forward differences), the root joint itself (always 0)
    is left out, and the norms are averaged over the other J - 1 joints. Returns (T - 1,) m/s:
    how fast the body moves about its root, whatever the root's own travel.
    """
    w = np.asarray(world, dtype=np.float64)
    if w.ndim != 3 or w.shape[2] != 3 or not 0 <= root < w.shape[1] or w.shape[1] < 2:
        raise InputError(f"root_relative_speed: expected (T, J >= 2, 3) with root < J, got {w.shape}, root {root}")
    if w.shape[0] < 2:
        return np.zeros(0)
    rel = np.delete(w - w[:, root: root + 1], root, axis=1)
    return np.linalg.norm(np.diff(rel, axis=0), axis=2).mean(axis=1) * fps


def per_second_speed(world: np.ndarray, root: int, fps: int) -> np.ndarray:
    """(S,) m/s: :func:`root_relative_speed` averaged over each whole second of a dance (T, J, 3) (the tail shorter
    than a second dropped); below 0.3 m/s the dancer is standing."""
    v = root_relative_speed(world, root, fps)
    n = v.shape[0] // fps
    return v[: n * fps].reshape(n, fps).mean(axis=1)


def speed_stats(world: np.ndarray, root: int, fps: float) -> tuple[float, float]:
    """(mean, coefficient of variation = std / mean) of :func:`root_relative_speed` over frames.

    The mean is in m/s; the CV is unitless (high for stop-and-go motion). ``nan`` for fewer than
    2 frames or a body that never moves.
    """
    v = root_relative_speed(world, root, fps)
    if v.size == 0:
        return float("nan"), float("nan")
    m = float(v.mean())
    return m, float(v.std() / m) if m > 0 else float("nan")


# ---------------------------------------------------------------------------------------------
# Floor
# ---------------------------------------------------------------------------------------------

def floor_heights(world: np.ndarray, fps: float, window_s: float = 1.0, up_axis: int = 1) -> np.ndarray:
    """Height of the lowest joint in each whole second: (T // n,) metres, n = round(window_s * fps).

    world: (T, J, 3) metres, axis ``up_axis`` up. For each non-overlapping window of n frames (the
    tail shorter than a window is dropped) the minimum over its frames and joints: where the feet
    meet the floor in that second (the minimum, not a mean, so lifting a foot does not count).
    """
    w = np.asarray(world, dtype=np.float64)
    if w.ndim != 3 or w.shape[2] != 3:
        raise InputError(f"floor_heights: expected (T, J, 3), got shape {w.shape}")
    n = max(1, int(round(window_s * fps)))
    low = w[:, :, up_axis].min(axis=1)
    m = low.shape[0] // n
    return low[: m * n].reshape(m, n).min(axis=1)


def floor_spread(world: np.ndarray, fps: float, window_s: float = 1.0, up_axis: int = 1) -> float:
    """p95 - p5 of :func:`floor_heights` (metres): 0 for one floor; ``nan`` when under one window."""
    h = floor_heights(world, fps, window_s, up_axis)
    if h.size == 0:
        return float("nan")
    return float(np.percentile(h, 95) - np.percentile(h, 5))


# ---------------------------------------------------------------------------------------------
# Foot skating
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ContactConfig:
    """When a foot joint is in contact with the floor, and when it skates.

    A foot joint is in contact at frame t when its height above the *local* floor is below
    ``height_m`` and its vertical speed is below ``vertical_speed``. The local floor at t is the
    lowest foot-joint height within ``floor_window_s`` centred on t: recorded performances here drift
    by up to 0.3 m over a song and the generated dances switch between floors, so one floor per dance
    would mark whole stretches as in the air or as touching. Velocities are central differences.
    A contact frame skates when the horizontal speed exceeds ``skate_speed``: 0.5 m/s is 2.5 cm per
    frame at 20 fps, the skid threshold of the common foot-skating ratio (GMD, Karunratanakul et al.
    2023: foot below 5 cm, moving more than 2.5 cm between 20-fps frames).
    """

    height_m: float = 0.05
    vertical_speed: float = 0.2  # m/s (1 cm per 20-fps frame)
    skate_speed: float = 0.5  # m/s
    floor_window_s: float = 1.0

    def __post_init__(self) -> None:
        if self.height_m <= 0 or self.vertical_speed <= 0 or self.skate_speed <= 0 or self.floor_window_s <= 0:
            raise InputError(f"ContactConfig: every threshold must be positive, got {self}")


FOOT_JOINTS_BY_SKELETON: dict[str, tuple[str, ...]] = {
    "dance-with-melody-21": ("left_heel", "left_toe", "right_heel", "right_toe"),
    "smpl-24": ("left_ankle", "left_toe", "right_ankle", "right_toe"),  # EDGE's PFC joints (7, 8, 10, 11)
    "coco-17+pelvis": ("left_ankle", "right_ankle"),
}
"""The joints that touch the floor, per skeleton: heel and toe points where the skeleton has them
(Dance with Melody), else ankle and toe (SMPL, as EDGE's physical foot contact score), else ankles."""


def foot_joints(skeleton: Skeleton) -> tuple[int, ...]:
    """Indices of the foot joints of a skeleton (see FOOT_JOINTS_BY_SKELETON; other skeletons: per
    side the heel and toe if named so, else ankle and toe, else the ankle). Raises InputError if none."""
    names = FOOT_JOINTS_BY_SKELETON.get(skeleton.name)
    if names is None:
        have = set(skeleton.joint_names)
        picked: list[str] = []
        for side in ("left", "right"):
            for group in (("heel", "toe"), ("ankle", "toe"), ("ankle",)):
                cand = [f"{side}_{g}" for g in group]
                if all(c in have for c in cand):
                    picked += cand
                    break
        names = tuple(picked)
    if not names:
        raise InputError(f"skeleton {skeleton.name}: no foot joints (heel/toe/ankle) to measure contact with")
    return tuple(skeleton.index(n) for n in names)


@dataclass(frozen=True)
class Skating:
    """Foot skating of one motion: mean horizontal speed in contact (m/s), share of contact frames
    skating, share of all foot-joint frames in contact, and the contact count (joint-frames)."""

    contact_speed: float
    skate_share: float
    contact_share: float
    contacts: int


def foot_skating(world: np.ndarray, feet: Sequence[int], fps: float, cfg: ContactConfig = ContactConfig(),
                 up_axis: int = 1) -> Skating:
    """Horizontal foot speed while in contact (see ContactConfig). world: (T, J, 3) metres; feet:
    foot joint indices. Contacts are pooled over the foot joints; no contact gives ``nan`` speeds."""
    w = np.asarray(world, dtype=np.float64)
    if w.ndim != 3 or w.shape[2] != 3:
        raise InputError(f"foot_skating: expected (T, J, 3), got shape {w.shape}")
    f = w[:, list(feet)]  # (T, F, 3)
    if f.shape[0] < 3 or f.shape[1] == 0:
        return Skating(float("nan"), float("nan"), float("nan"), 0)
    h = f[..., up_axis]
    low = h.min(axis=1)
    from scipy.ndimage import minimum_filter1d

    half = max(0, int(round(cfg.floor_window_s * fps)) // 2)
    floor = minimum_filter1d(low, 2 * half + 1, mode="nearest")  # (T,) the lowest foot within the window
    vel = np.gradient(f, axis=0) * fps
    horiz = [a for a in range(3) if a != up_axis]
    h_speed = np.linalg.norm(vel[..., horiz], axis=2)
    contact = (h - floor[:, None] < cfg.height_m) & (np.abs(vel[..., up_axis]) < cfg.vertical_speed)
    n = int(contact.sum())
    share = float(contact.mean())
    if n == 0:
        return Skating(float("nan"), float("nan"), share, 0)
    s = h_speed[contact]
    return Skating(float(s.mean()), float(np.mean(s > cfg.skate_speed)), share, n)


# ---------------------------------------------------------------------------------------------
# Jumps and beat RMS
# ---------------------------------------------------------------------------------------------

def frame_steps(world: np.ndarray, impossible: np.ndarray | None = None) -> np.ndarray:
    """The largest per-frame joint displacement of every frame step of ``world`` (T, J, 3)
    (:func:`engine.evaluation.metrics.per_frame_motion`), without the steps into or out of a frame ``impossible``
    (T,) bool marks (a real recording's glitch its cleaning found, which no dance of the library can contain)."""
    s = per_frame_motion(world)
    if impossible is None or not s.size:
        return s
    bad = np.asarray(impossible, bool)[: world.shape[0]]
    bad = np.pad(bad, (0, world.shape[0] - bad.shape[0]))
    return s[~(bad[:-1] | bad[1:])]


def jump_stats(world: np.ndarray, q: float = 99.9, impossible: np.ndarray | None = None) -> tuple[float, float]:
    """(q-th percentile, max) over frame steps of the largest per-frame joint displacement (metres
    per frame at the motion's own rate), from :func:`frame_steps`; ``nan`` if T < 2."""
    s = frame_steps(world, impossible)
    if s.size == 0:
        return float("nan"), float("nan")
    return float(np.percentile(s, q)), float(s.max())


@dataclass(frozen=True)
class BeatRms:
    """Motion beats against music beats: n motion beats inside the music's beat span, the mean squared
    distance to the nearest music beat (s^2), and its expectation for beats at random phase (s^2)."""

    n: int
    mean_sq: float
    random_mean_sq: float

    @property
    def rms_s(self) -> float:
        return float(np.sqrt(self.mean_sq)) if self.n else float("nan")

    @property
    def ratio(self) -> float:
        """RMS distance over the random-phase RMS: 0 on the beat, about 1 at random phase, sqrt(3) for
        beats always half a period off (the off-beat)."""
        return float(np.sqrt(self.mean_sq / self.random_mean_sq)) if self.n and self.random_mean_sq > 0 \
            else float("nan")


def beat_rms(motion_beats_s: np.ndarray | Sequence[float], music_beats_s: np.ndarray | Sequence[float]) -> BeatRms:
    """RMS distance from motion beats to the nearest music beat, with the random-phase reference.

    motion_beats_s (Bd,), music_beats_s (Bm,) seconds. Only motion beats within [first, last] music
    beat count (outside it the nearest distance has no bound). For a motion beat in the music beat
    interval of length P, a beat at uniformly random phase in that interval is at distance uniform on
    [0, P / 2] from its nearest music beat, so its expected squared distance is P^2 / 12; the
    reference is the mean of that over the same motion beats (computed analytically, no sampling).
    Fewer than 2 music beats or no motion beat inside gives n = 0 (``nan`` RMS and ratio).
    """
    _, dist, period = beat_distances(motion_beats_s, music_beats_s)
    if dist.size == 0:
        return BeatRms(0, float("nan"), float("nan"))
    return BeatRms(int(dist.size), float(np.mean(dist**2)), float(np.mean(period**2) / 12.0))


def beat_recall(motion_beats_s: np.ndarray | Sequence[float], music_beats_s: np.ndarray | Sequence[float]
                ) -> tuple[int, int]:
    """(music beats with a motion beat within a quarter of their beat interval, music beats counted): beat RMS's
    other half. Beat RMS asks only whether the motion beats there are near a beat, so a dance that stops marking
    the beat (a glide with few speed minima) scores well on it; this says how many beats were danced. The music
    beats between the first and the last (each needs an interval on both sides); (0, 0) with fewer than 3."""
    d = np.sort(_beat_times(motion_beats_s, "motion beats"))
    m = np.sort(_beat_times(music_beats_s, "music beats"))
    if m.size < 3:
        return 0, 0
    inner = m[1:-1]
    tol = 0.25 * np.minimum(np.diff(m)[:-1], np.diff(m)[1:])
    if d.size == 0:
        return 0, int(inner.size)
    i = np.clip(np.searchsorted(d, inner), 1, max(d.size - 1, 1))
    near = np.minimum(np.abs(d[np.minimum(i, d.size - 1)] - inner), np.abs(d[i - 1] - inner))
    return int((near <= tol).sum()), int(inner.size)


def beat_distances(motion_beats_s: np.ndarray | Sequence[float], music_beats_s: np.ndarray | Sequence[float]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(the motion beats within [first, last] music beat (B,) s, each one's distance to the nearest music beat (B,)
    s, the music beat interval it lies in (B,) s); all empty with fewer than 2 music beats (:func:`beat_rms`)."""
    d = _beat_times(motion_beats_s, "motion beats")
    m = _beat_times(music_beats_s, "music beats")
    if m.size < 2:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    d = d[(d >= m[0]) & (d <= m[-1])]
    i = np.clip(np.searchsorted(m, d, side="right") - 1, 0, m.size - 2)
    lo, hi = m[i], m[i + 1]
    return d, np.minimum(d - lo, hi - d), hi - lo


def pool_beat_rms(parts: Sequence[BeatRms]) -> BeatRms:
    """Several pieces' BeatRms as one, weighting every motion beat equally."""
    ok = [p for p in parts if p.n]
    n = sum(p.n for p in ok)
    if n == 0:
        return BeatRms(0, float("nan"), float("nan"))
    return BeatRms(n, sum(p.n * p.mean_sq for p in ok) / n, sum(p.n * p.random_mean_sq for p in ok) / n)
