"""One floor for every clip: the lift that puts each moment's lowest point of the body on y = 0.

The library's import cleaning (engine.motion.cleaning.floor_curve) puts the floor at the median height of the
lowest joint while it stands still. That is one floor per take, but not one floor for the dance built from many
takes: the lowest joint of a second sits 0-8 cm below y = 0 depending on the take and the move (the median
second of the default library at -1.8 cm for ballroom and -2.9 cm for street, its 5th-95th percentiles 6-7 cm
apart), so a join from one take to another shifts the feet up or down, and a street dance's toes sink through
the floor the viewer draws.

Here the floor under a frame is where the body's lowest point goes in the ``window_s`` around it (a rolling
minimum: a jump or a flip shorter than half the window still lands inside it, so it is not pulled down),
smoothed over ``smooth_s`` so the lift changes slowly (a 5-cm change takes a second: 5 cm/s, under the
slowest foot's speed), and the lift is minus that, clamped to ``max_lift_m``. The motion's own vertical
moves (a bounce, a crouch, a jump) are kept; only the slow drift of its floor goes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class GroundConfig:
    """window_s: the rolling minimum's window (s); smooth_s: the box smoothing of it (s); max_lift_m: the most
    a frame is moved up or down (m): a take whose floor the cleaning put far off is corrected no further."""

    window_s: float = 1.5
    smooth_s: float = 1.0
    max_lift_m: float = 0.15

    def __post_init__(self) -> None:
        if not (self.window_s > 0 and self.smooth_s >= 0 and self.max_lift_m >= 0):
            raise InputError(f"GroundConfig: bad values {self}")


DEFAULT_GROUND = GroundConfig()


def _box_mean(x: np.ndarray, n: int) -> np.ndarray:
    """(T,) the mean of x (T,) over the n (odd) frames centred on each frame, the ends held."""
    h = n // 2
    if h == 0 or x.shape[0] == 0:
        return x.copy()
    c = np.concatenate([[0.0], np.cumsum(np.pad(x, h, mode="edge"))])
    return (c[n:] - c[:-n]) / n


def lowest_heights(joints: np.ndarray, root_y: np.ndarray) -> np.ndarray:
    """(T,) float64 metres: the lowest joint's height in every frame, joints (T, J, 3) root-relative metres
    (y up) and root_y (T,) the root's height."""
    j = np.asarray(joints)
    if j.ndim != 3 or j.shape[2] != 3 or np.shape(root_y) != j.shape[:1]:
        raise InputError(f"lowest_heights: expected (T, J, 3) and (T,), got {j.shape} and {np.shape(root_y)}")
    return j[:, :, 1].min(axis=1).astype(np.float64) + np.asarray(root_y, np.float64)


def ground_lift(low: np.ndarray, fps: int, cfg: GroundConfig = DEFAULT_GROUND) -> np.ndarray:
    """(T,) float32 metres to add to the root's height of one continuous motion so that the lowest point of
    every moment is on y = 0; low (T,) the lowest joint's height per frame (``lowest_heights``)."""
    x = np.asarray(low, np.float64)
    if x.ndim != 1:
        raise InputError(f"ground_lift: expected (T,), got shape {x.shape}")
    if x.shape[0] == 0:
        return np.zeros(0, np.float32)
    from scipy.ndimage import minimum_filter1d  # build time only: the server never computes a lift

    floor = minimum_filter1d(x, int(round(cfg.window_s * fps)) | 1, mode="nearest")  # the ends held
    floor = _box_mean(floor, int(round(cfg.smooth_s * fps)) | 1)
    return np.clip(-floor, -cfg.max_lift_m, cfg.max_lift_m).astype(np.float32)


def runs_of_clips(first: np.ndarray, clip_len: int) -> list[tuple[int, int]]:
    """[start, end) frame runs that the clips [first, first + clip_len) cover, overlapping clips merged (clips
    of one take overlap; two takes' clips at most touch, so a run never crosses from one take to the next)."""
    out: list[tuple[int, int]] = []
    for f in np.sort(np.asarray(first, np.int64)):
        a, b = int(f), int(f) + int(clip_len)
        if out and a < out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def frame_lifts(frames: np.ndarray, frame_root: np.ndarray, first: np.ndarray, clip_len: int, fps: int,
                cfg: GroundConfig = DEFAULT_GROUND) -> np.ndarray:
    """(N,) float32 the ground lift of every library frame, frames (N, J, 3) root-relative and frame_root (N, 3)
    metres, computed over each run of clips (``runs_of_clips``) on its own; frames no clip covers get 0."""
    out = np.zeros(frames.shape[0], np.float32)
    for a, b in runs_of_clips(first, clip_len):
        out[a:b] = ground_lift(lowest_heights(frames[a:b], frame_root[a:b, 1]), fps, cfg)
    return out
