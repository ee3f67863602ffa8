"""`choreograph record`: a subscription written to BVH (positions to rotations, engine/motion/bvh.py), NPZ, or from
the streamed bone rotations to VRM Animation (.vrma) or the mannequin dancing (.glb) (engine/export/)."""

from __future__ import annotations

import asyncio
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from engine.errors import InputError
from engine.export.formats import RIG_FORMATS, output_format, rig_bytes, rig_motion
from engine.motion.bones import BONE_NAMES, nlerp
from engine.motion.bvh import positions_to_bvh
from engine.motion.skeleton import Skeleton
from engine.wire import Hello

from .subscribe import Frame, Subscription

log = logging.getLogger(__name__)

FORMATS = (".bvh", ".npz", ".vrma", ".glb")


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


def same_rig(a: Hello, b: Hello) -> bool:
    """Two hellos announce frames of one shape (a reconnect's new hello, or a failover server's): the same rate,
    joints and bones."""
    return (a.fps == b.fps and tuple(a.joint_names) == tuple(b.joint_names) and tuple(a.parents) == tuple(b.parents)
            and tuple(a.bone_names) == tuple(b.bone_names))


def assemble(frames: list[Frame]) -> Recording:
    """The frames of the first stream among ``frames``, in order, gaps filled."""
    if not frames:
        raise InputError("nothing was recorded (no frame arrived)")
    first = frames[0]
    same = [f for f in frames if f.stream == first.stream and same_rig(f.hello, first.hello)]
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
    ``lost``, or another stream begins), or ``stop`` is set. A reconnect to the same stream is a gap (filled in),
    not its end."""
    frames: list[Frame] = []
    limit = None if seconds is None else max(1, int(round(seconds * sub.fps)))
    stopper = asyncio.ensure_future(stop.wait()) if stop is not None else None
    if stopper is not None:
        stopper.add_done_callback(lambda _: sub.close())
    sub.stop_on_end = True
    try:
        async for f in sub:
            if frames and (f.stream != frames[0].stream or not same_rig(f.hello, frames[0].hello)):
                break
            frames.append(f)
            if limit is not None and f.frame - frames[0].frame + 1 >= limit:
                break
    finally:
        if stopper is not None:
            stopper.cancel()
    return assemble(frames)


def rig_file(rec: Recording, ext: str) -> bytes:
    """The .vrma or .glb bytes of a recording: the streamed bone rotations against the hello's rest pose, the
    hips at the root joint; a stream without rotations is retargeted from its positions when it can be."""
    h = rec.hello
    if tuple(h.bone_names) == BONE_NAMES and rec.rotations.shape[1:] == (len(BONE_NAMES), 4):
        root = rec.positions[:, rec.skeleton.root]
        return rig_bytes(ext, rec.rotations, root, h.fps, np.asarray(h.bone_rest, np.float64), h.floor_y)
    rotations, root = rig_motion(rec.positions - np.array([0.0, h.floor_y, 0.0], np.float32), rec.skeleton)
    return rig_bytes(ext, rotations, root, h.fps)


def save(rec: Recording, path: str | Path) -> Path:
    """Write ``rec`` as .bvh (metres, y up; positions exact, see engine/motion/bvh.py), .npz (every array), .vrma
    or .glb (``rig_file``). Another extension: ConfigError listing the formats."""
    out = Path(path)
    ext = output_format(str(out), FORMATS)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    if ext == ".bvh":
        tmp.write_text(positions_to_bvh(rec.positions, rec.skeleton, rec.hello.fps), encoding="utf-8")
    elif ext in RIG_FORMATS:
        tmp.write_bytes(rig_file(rec, ext))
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
