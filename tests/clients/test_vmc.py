"""The VMC bridge's bundles decoded by an independent OSC reader: the exact addresses and type tags of the
VMC protocol (protocol.vmc.info), OK and T in every frame, every bone the rig solves (toes when the stream
has them) or the set asked for, and a root that, composed with the bones in Unity's axes, puts every bone
where the stream has it (mirrored) with the feet on Unity's floor."""

from __future__ import annotations

import asyncio
import struct
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from clients.subscribe import Frame
from clients.vmc import (
    UPPER_BODY,
    VRM_BONES,
    VmcEncoder,
    parse_bone_set,
    run_bridge,
    to_unity_position,
    unity_bone_name,
)
from engine.errors import ConfigError
from engine.motion.bones import BONE_NAMES, BONE_PARENTS, forward_kinematics
from engine.motion.canonical import CANONICAL_RIG
from engine.wire import Hello

FLOOR_Y = 0.25  # the stream's floor height (the rig's rest pose stands on y = 0)


# ---------------------------------------------------------------------------------------------- an OSC reader
def _string(data: bytes, i: int) -> tuple[str, int]:
    end = data.index(b"\0", i)
    return data[i:end].decode(), (end // 4 + 1) * 4


def read_message(data: bytes) -> tuple[str, str, list[Any]]:
    """(address, type tags, arguments) of one OSC 1.0 message, read by the spec, not by the code under test."""
    address, i = _string(data, 0)
    tags, i = _string(data, i)
    assert tags.startswith(",")
    args: list[Any] = []
    for t in tags[1:]:
        if t == "i":
            args.append(struct.unpack(">i", data[i:i + 4])[0])
            i += 4
        elif t == "f":
            args.append(struct.unpack(">f", data[i:i + 4])[0])
            i += 4
        elif t == "s":
            s, i = _string(data, i)
            args.append(s)
        else:
            raise AssertionError(f"unexpected type tag {t!r}")
    assert i == len(data), "trailing bytes after the arguments"
    return address, tags, args


def read_bundle(data: bytes) -> list[tuple[str, str, list[Any]]]:
    assert data[:8] == b"#bundle\0"
    assert struct.unpack(">Q", data[8:16])[0] == 1  # timetag 1: immediately
    out, i = [], 16
    while i < len(data):
        (n,) = struct.unpack(">i", data[i:i + 4])
        out.append(read_message(data[i + 4:i + 4 + n]))
        i += 4 + n
    return out


# ---------------------------------------------------------------------------------------------- a stream
def hello_of(names: tuple[str, ...] = BONE_NAMES, parents: tuple[int, ...] = BONE_PARENTS,
             rest: np.ndarray | None = None) -> Hello:
    sk = CANONICAL_RIG.skeleton
    return Hello(fps=20, joint_names=sk.joint_names, parents=sk.parents,
                 rest_offsets=np.zeros((len(sk.joint_names), 3), np.float32), latency_s=0.0, state="streaming",
                 bone_names=names, bone_parents=parents,
                 bone_rest=(CANONICAL_RIG.rest_heads if rest is None else rest).astype(np.float32), floor_y=FLOOR_Y)


def dance(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n random poses of the canonical rig: (world joints (n, J, 3), bone heads (n, B, 3), rotations (n, B, 4)),
    standing on FLOOR_Y, wandering about the floor."""
    rng = np.random.default_rng(seed)
    q = Rotation.from_rotvec(rng.normal(0, 0.4, (n * len(BONE_NAMES), 3))).as_quat().reshape(n, -1, 4)
    root = CANONICAL_RIG.rest_heads[0] + np.c_[rng.uniform(-1, 1, n), FLOOR_Y + rng.uniform(-0.2, 0.1, n),
                                               rng.uniform(-1, 1, n)]
    world, heads = forward_kinematics(CANONICAL_RIG, q, root)
    return world, heads, q


def frame_of(hello: Hello, positions: np.ndarray, rotations: np.ndarray, i: int = 0) -> Frame:
    return Frame(seq=i, t=i / 20, frame=i, stream=1, sent=0.0, received=0.0, positions=positions.astype(np.float32),
                 rotations=rotations.astype(np.float32), beat=False, music_beat=False, missed=0, hello=hello, url="")


# ---------------------------------------------------------------------------------------------- the tests
def test_bundle_addresses_and_type_tags_follow_the_vmc_spec():
    hello = hello_of()
    world, _, q = dance(1)
    msgs = read_bundle(VmcEncoder(hello).bundle(frame_of(hello, world[0], q[0]), 2.5))
    assert msgs[0] == ("/VMC/Ext/OK", ",iii", [1, 3, 0])  # loaded, calibrated, normal mode (v2.5)
    assert msgs[1][:2] == ("/VMC/Ext/T", ",f") and msgs[1][2] == [2.5]
    assert msgs[2][:2] == ("/VMC/Ext/Root/Pos", ",sfffffff") and msgs[2][2][0] == "root"
    bones = msgs[3:]
    assert all(m[:2] == ("/VMC/Ext/Bone/Pos", ",sfffffff") for m in bones)
    assert [m[2][0] for m in bones] == [unity_bone_name(n) for n in BONE_NAMES]
    solved = {"Hips", "Spine", "Chest", "Neck", "Head", "LeftShoulder", "RightShoulder", "LeftUpperArm",
              "RightUpperArm", "LeftLowerArm", "RightLowerArm", "LeftHand", "RightHand", "LeftUpperLeg",
              "RightUpperLeg", "LeftLowerLeg", "RightLowerLeg", "LeftFoot", "RightFoot"}
    assert {m[2][0] for m in bones} == solved  # every bone the rig solves, by its HumanBodyBones name
    for m in bones:
        assert abs(np.linalg.norm(m[2][4:]) - 1) < 1e-6


def unity_fk(msgs: list[tuple[str, str, list[Any]]], names: tuple[str, ...], parents: tuple[int, ...]) -> np.ndarray:
    """What a Unity receiver does with a bundle: root transform, then each bone's local position and
    rotation under its parent (Unity's q * v is the same quaternion algebra). Returns (B, 3) bone heads."""
    root = next(m[2] for m in msgs if m[0] == "/VMC/Ext/Root/Pos")
    root_p, root_q = np.array(root[1:4]), Rotation.from_quat(root[4:8])
    bone = {m[2][0]: (np.array(m[2][1:4]), Rotation.from_quat(m[2][4:8])) for m in msgs if m[0] == "/VMC/Ext/Bone/Pos"}
    heads, rots = np.zeros((len(names), 3)), [root_q] * len(names)
    for b, (name, p) in enumerate(zip(names, parents, strict=True)):
        pos, q = bone[unity_bone_name(name)]
        parent_p, parent_q = (root_p, root_q) if p < 0 else (heads[p], rots[p])
        heads[b] = parent_p + parent_q.apply(pos)
        rots[b] = parent_q * q
    return heads


def test_root_and_bones_put_every_bone_where_the_stream_has_it():
    """Root (the hips' translation, identity rotation) composed with the local bones gives each bone head
    of the stream's pose, x mirrored, less the floor height; the rest pose puts the root at the origin."""
    hello = hello_of()
    enc = VmcEncoder(hello)
    world, heads, q = dance(6, seed=1)
    for i in range(len(world)):
        msgs = read_bundle(enc.bundle(frame_of(hello, world[i], q[i], i), i / 20))
        root = msgs[2][2]
        assert root[4:8] == [0.0, 0.0, 0.0, 1.0]
        want = to_unity_position(heads[i] - [0.0, FLOOR_Y, 0.0])
        assert np.allclose(unity_fk(msgs, BONE_NAMES, BONE_PARENTS), want, atol=1e-5)
        hips_rest = CANONICAL_RIG.rest_heads[0]
        assert np.allclose(root[1:4], to_unity_position(heads[i, 0] - [0.0, FLOOR_Y, 0.0] - hips_rest), atol=1e-5)
    rest_world, _ = forward_kinematics(CANONICAL_RIG, np.tile([0.0, 0, 0, 1], (1, len(BONE_NAMES), 1)),
                                       (CANONICAL_RIG.rest_heads[0] + [0, FLOOR_Y, 0])[None])
    rest = read_bundle(enc.bundle(frame_of(hello, rest_world[0], np.tile([0.0, 0, 0, 1], (len(BONE_NAMES), 1))), 0))
    assert np.allclose(rest[2][2][1:4], 0, atol=1e-6)  # standing still at the origin: the root stays put


def test_toes_are_sent_when_the_stream_has_them():
    names = BONE_NAMES + ("leftToes", "rightToes")
    parents = BONE_PARENTS + (BONE_NAMES.index("leftFoot"), BONE_NAMES.index("rightFoot"))
    rest = np.vstack([CANONICAL_RIG.rest_heads, CANONICAL_RIG.rest_heads[[15, 18]] + [0, -0.04, 0.12]])
    hello = hello_of(names, parents, rest)
    world, _, q = dance(1, seed=2)
    rot = np.vstack([q[0], Rotation.from_euler("x", [[20], [-10]], degrees=True).as_quat()])
    msgs = read_bundle(VmcEncoder(hello).bundle(frame_of(hello, world[0], rot), 0.0))
    toes = {m[2][0]: m[2][1:] for m in msgs if m[0] == "/VMC/Ext/Bone/Pos" and "Toes" in m[2][0]}
    assert set(toes) == {"LeftToes", "RightToes"}
    assert np.allclose(toes["LeftToes"][:3], [-0.0, -0.04, 0.12], atol=1e-6)  # the rest offset from the foot
    assert np.allclose(toes["LeftToes"][3:], rot[-2] * [1, -1, -1, 1], atol=1e-6)  # mirrored rotation


def test_bone_sets():
    assert parse_bone_set("all") is None
    assert parse_bone_set("UPPER") == UPPER_BODY
    assert parse_bone_set("hips, LeftUpperArm ,leftThumbMetacarpal") == {"hips", "leftUpperArm",
                                                                         "leftThumbMetacarpal"}
    assert unity_bone_name("leftThumbMetacarpal") == "LeftThumbProximal"
    assert unity_bone_name("rightThumbProximal") == "RightThumbIntermediate" and len(VRM_BONES) == 55
    # a name that is VRM in one case and Unity in another is the exact one: VRM's leftThumbProximal is not Unity's
    # LeftThumbProximal (VRM's leftThumbMetacarpal)
    assert parse_bone_set("leftThumbProximal") == {"leftThumbProximal"}
    assert parse_bone_set("LeftThumbProximal") == {"leftThumbMetacarpal"}
    assert parse_bone_set("LeftThumbIntermediate") == {"leftThumbProximal"}
    for bad in ("", "hips,tail", "everything"):
        with pytest.raises(ConfigError, match="--bones"):
            parse_bone_set(bad)
    hello = hello_of()
    world, _, q = dance(1, seed=3)
    upper = read_bundle(VmcEncoder(hello, UPPER_BODY).bundle(frame_of(hello, world[0], q[0]), 0.0))
    sent = [m[2][0] for m in upper if m[0] == "/VMC/Ext/Bone/Pos"]
    assert sent == [unity_bone_name(n) for n in BONE_NAMES if "Leg" not in n and "Foot" not in n]
    assert [m[0] for m in upper[:3]] == ["/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Root/Pos"]
    enc = VmcEncoder(hello, parse_bone_set("head,leftToes"))
    assert enc.names == ["Head"] and enc.missing == ["leftToes"]  # what the stream lacks is skipped
    msgs = read_bundle(enc.bundle(frame_of(hello, world[0], q[0]), 0.0))
    head = BONE_NAMES.index("head")
    assert np.allclose(msgs[3][2][1:4], to_unity_position(CANONICAL_RIG.rest_offsets()[head]), atol=1e-6)
    with pytest.raises(ConfigError, match="none of the bones"):
        VmcEncoder(hello, frozenset({"leftToes"}))


class Receiver(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.packets: list[bytes] = []
        self.changed = asyncio.Event()

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.packets.append(data)
        self.changed.set()


async def test_the_bridge_sends_one_bundle_with_ok_and_t_per_frame(timeout, caplog):
    hello = hello_of()
    world, _, q = dance(12, seed=4)

    async def frames() -> AsyncIterator[Frame]:
        for i in range(len(world)):
            yield frame_of(hello, world[i], q[i], i)

    loop = asyncio.get_running_loop()
    transport, rx = await loop.create_datagram_endpoint(Receiver, local_addr=("127.0.0.1", 0))
    try:
        port = transport.get_extra_info("sockname")[1]
        sent = await asyncio.wait_for(run_bridge(frames(), "127.0.0.1", port, UPPER_BODY), timeout)  # type: ignore[arg-type]
        while len(rx.packets) < sent:
            rx.changed.clear()
            await asyncio.wait_for(rx.changed.wait(), timeout)
    finally:
        transport.close()
    assert sent == len(world) == len(rx.packets)
    times = []
    for data in rx.packets:
        msgs = read_bundle(data)
        assert msgs[0] == ("/VMC/Ext/OK", ",iii", [1, 3, 0]) and msgs[1][0] == "/VMC/Ext/T"
        assert {m[2][0] for m in msgs[3:]} == {unity_bone_name(n) for n in BONE_NAMES if n in UPPER_BODY}
        times.append(msgs[1][2][0])
    assert np.all(np.diff(times) >= 0)
    assert "the stream has no" not in caplog.text  # a named set sends what the stream has of it, quietly
    one = [frame_of(hello, world[0], q[0])]

    async def first() -> AsyncIterator[Frame]:
        for f in one:
            yield f

    assert await run_bridge(first(), "127.0.0.1", port, parse_bone_set("head,leftToes")) == 1  # type: ignore[arg-type]
    assert "the stream has no leftToes" in caplog.text  # a bone asked for by name and missing is said


def test_vmc_options_parse():
    from stream.cli.main import build_parser

    args = build_parser().parse_args(["vmc", "ws://127.0.0.1:9/poses", "--to", "192.0.2.1", "--port", "39540",
                                      "--fps", "30", "--bones", "upper"])
    assert args.to == ("192.0.2.1", 39539) and args.port == 39540 and args.fps == 30 and args.bones == UPPER_BODY
    assert build_parser().parse_args(["vmc", "ws://h:1"]).bones is None
    for bad in (["--bones", "tail"], ["--port", "0"], ["--port", "x"], ["--fps", "25"]):
        with pytest.raises(SystemExit) as exc:
            build_parser().parse_args(["vmc", "ws://h:1", *bad])
        assert exc.value.code == 2
