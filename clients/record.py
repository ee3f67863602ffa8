"""`choreograph record`: a subscription written to BVH (positions to rotations, engine/motion/bvh.py) or NPZ."""

from __future__ import annotations

import asyncio
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from engine.errors import ConfigError, InputError
from engine.motion.bvh import positions_to_bvh
from engine.motion.retarget import nlerp
from engine.motion.skeleton import Skeleton
from engine.wire import Hello

from .subscribe import Frame, Subscription

log = logging.getLogger(__name__)

FORMATS = (".bvh", ".npz")


@dataclass(frozen=True, eq=False)
class Recording:
    """Frames of one stream at one fps, missed frames filled in (positions linearly, rotations by nlerp)."""

    hello: Hello
    t: np.ndarray  # (T,) music time
    positions: np.ndarray  # (T, J, 3)
    rotations: np.ndarray  # (T, B, 4)
    received: np.ndarray  # (T,) bool: False where a missed frame was filled in
    stream: int

    @property
    def n_frames(self) -> int:
        return int(self.t.shape[0])

    @property
    def missed(self) -> int:
        return int((~self.received).sum())

    @property
    def skeleton(self) -> Skeleton:
        h = self.hello
        return Skeleton(h.skeleton or "recorded", h.joint_names, h.parents)


def assemble(frames: list[Frame]) -> Recording:
    """The frames of the first stream among ``frames``, in order, gaps filled."""
    if not frames:
        raise InputError("nothing was recorded (no frame arrived)")
    first = frames[0]
    same = [f for f in frames if f.stream == first.stream and f.hello is first.hello]
    idx = np.array([f.frame for f in same])
    keep = np.concatenate([[True], np.diff(idx) > 0])  # in order, no repeats
    same = [f for f, k in zip(same, keep, strict=True) if k]
    idx = idx[keep]
    n = int(idx[-1] - idx[0] + 1)
    j, b = first.positions.shape[0], first.rotations.shape[0]
    pos = np.zeros((n, j, 3), np.float32)
    rot = np.zeros((n, b, 4), np.float32)
    got = np.zeros(n, bool)
    for f, i in zip(same, idx - idx[0], strict=True):
        pos[i], rot[i], got[i] = f.positions, f.rotations, True
    have = np.flatnonzero(got)
    for i in np.flatnonzero(~got):
        lo, hi = have[have < i].max(), have[have > i].min()
        a = float((i - lo) / (hi - lo))
        pos[i] = (1 - a) * pos[lo] + a * pos[hi]
        if b:
            rot[i] = nlerp(rot[lo], rot[hi], a)
    fps = first.hello.fps
    return Recording(first.hello, (idx[0] + np.arange(n)) / fps, pos, rot, got, first.stream)


async def record(sub: Subscription, seconds: float | None = None, stop: asyncio.Event | None = None) -> Recording:
    """Frames from ``sub`` until ``seconds`` of music were recorded, the stream ends (a status ``ended`` or
    ``lost``, or another stream begins), or ``stop`` is set."""
    frames: list[Frame] = []
    limit = None if seconds is None else max(1, int(round(seconds * sub.fps)))
    stopper = asyncio.ensure_future(stop.wait()) if stop is not None else None
    if stopper is not None:
        stopper.add_done_callback(lambda _: sub.close())
    sub.stop_on_end = True
    try:
        async for f in sub:
            if frames and (f.stream != frames[0].stream or f.hello is not frames[0].hello):
                break
            frames.append(f)
            if limit is not None and f.frame - frames[0].frame + 1 >= limit:
                break
    finally:
        if stopper is not None:
            stopper.cancel()
    return assemble(frames)


def save(rec: Recording, path: str | Path) -> Path:
    """Write ``rec`` as .bvh (metres, y up; positions exact, see engine/motion/bvh.py) or .npz (every array)."""
    out = Path(path)
    ext = out.suffix.lower()
    if ext not in FORMATS:
        raise ConfigError(f"{out}: the recording format is taken from the extension: {' or '.join(FORMATS)}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    if ext == ".bvh":
        tmp.write_text(positions_to_bvh(rec.positions, rec.skeleton, rec.hello.fps), encoding="utf-8")
    else:
        h = rec.hello
        meta = {"fps": h.fps, "skeleton": h.skeleton, "joint_names": list(h.joint_names), "parents": list(h.parents),
                "bone_names": list(h.bone_names), "bone_parents": list(h.bone_parents), "stream": rec.stream,
                "quaternion": "xyzw", "units": h.units, "up": h.up, "handedness": h.handedness, "floor_y": h.floor_y}
        with tmp.open("wb") as fh:
            np.savez(fh, t=rec.t, positions=rec.positions, rotations=rec.rotations, received=rec.received,
                     bone_rest=np.asarray(h.bone_rest), rest_offsets=np.asarray(h.rest_offsets),
                     meta=np.array(json.dumps(meta)))
    tmp.replace(out)
    log.info("wrote %s: %d frames (%d missed and filled in)", out, rec.n_frames, rec.missed)
    return out
