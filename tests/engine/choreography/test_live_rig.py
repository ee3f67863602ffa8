"""The live stream on the canonical rig: FK of the streamed rotations is the streamed positions, bones keep length."""

from __future__ import annotations

import numpy as np

from engine.choreography.choreographer import EngineConfig
from engine.choreography.hops import HopScheduler
from engine.choreography.live import LiveDancer
from engine.config import FULL_LATENCY_S
from engine.motion.bones import forward_kinematics
from engine.motion.canonical import CANONICAL_RIG, CANONICAL_SKELETON, is_canonical
from stream.net.server import library_rig


def test_the_default_library_streams_poses_its_rotations_reproduce(server_loaded, server_song) -> None:
    assert is_canonical(server_loaded.library.skeleton)
    rig = library_rig(server_loaded)
    assert rig is CANONICAL_RIG and rig.floor_y == 0.0
    dancer = LiveDancer(server_loaded.choreographer(EngineConfig(k=64)), FULL_LATENCY_S, rig=rig)
    nodes = list(dancer.begin().nodes)
    sched = HopScheduler()
    for hop in [*sched.feed(server_song), sched.finish()]:
        nodes += dancer.hop(hop).nodes
    world = np.concatenate([n.world for n in nodes]).astype(np.float64)
    rot = np.concatenate([n.rotations for n in nodes])
    fk, _ = forward_kinematics(rig, rot, world[:, CANONICAL_SKELETON.root])
    err = np.linalg.norm(fk - world, axis=-1)
    # the issue asks for median <= 1 cm and max <= 3 cm; the stream is the rig's pose, so float32 rounding
    assert np.median(err) < 1e-4 and err.max() < 1e-3, (np.median(err), err.max())
    rest = rig.rest_joints()
    sk = CANONICAL_SKELETON
    for a, b in (("left_shoulder", "left_elbow"), ("right_knee", "right_ankle"), ("left_ankle", "left_toe")):
        ia, ib = sk.index(a), sk.index(b)
        length = np.linalg.norm(world[:, ia] - world[:, ib], axis=-1)
        assert np.abs(length - np.linalg.norm(rest[ia] - rest[ib])).max() < 1e-3
    assert np.median(world[:, :, 1].min(axis=1)) < 0.05  # standing on the rig's floor (y = 0)
