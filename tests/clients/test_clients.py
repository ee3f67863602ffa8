"""The clients against a real server on port 0: subscribe (typed frames, missed frames, reconnects, URL
lists), the VMC bridge into a python-osc receiver on loopback, and the recorder (BVH and NPZ)."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage
from pythonosc.osc_packet import OscPacket
from scipy.spatial.transform import Rotation

from clients.record import assemble, record, save
from clients.subscribe import Frame, Subscription, pose_url, subscribe
from clients.vmc import VmcEncoder, osc_bundle, osc_message, run_bridge, to_unity_position, to_unity_rotation
from engine.choreography.choreographer import EngineConfig
from engine.errors import ConfigError
from engine.motion.bones import BONE_NAMES, forward_kinematics, solve_rotations
from engine.wire import Hello, from_wire
from stream.live.clock import Clock
from stream.live.sources import ReplaySource
from stream.net.config import ServerConfig
from stream.net.server import ChoreoServer

RATE = 20.0
SECONDS = 4.0


@asynccontextmanager
async def running(loaded, clock: Clock, **cfg: Any) -> AsyncIterator[ChoreoServer]:
    cfg.setdefault("queue_frames", 4096)
    cfg.setdefault("warm_up", False)
    server = ChoreoServer(loaded, EngineConfig(), ServerConfig(port=0, latency_s=cfg.pop("latency_s", 0.0), **cfg),
                          clock)
    await server.start()
    try:
        yield server
    finally:
        await server.stop()


@pytest.fixture(scope="module")
def song(server_song) -> np.ndarray:
    return server_song[: int(SECONDS * 24_000)]


# ---------------------------------------------------------------------------------------------- subscribe
def test_pose_url_fills_in_path_and_fps():
    assert pose_url("127.0.0.1:8765", 30) == "ws://127.0.0.1:8765/poses?fps=30"
    assert pose_url("http://h:1/", 60) == "ws://h:1/poses?fps=60"
    assert pose_url("ws://h:1/poses?fps=60") == "ws://h:1/poses?fps=60"  # the address the server prints
    assert pose_url("ws://h:1/poses?fps=30", 30) == "ws://h:1/poses?fps=30"
    assert pose_url("ws://h:1/poses/stage-b") == "ws://h:1/poses/stage-b?fps=20"
    with pytest.raises(ConfigError, match="asks for fps=20 and the command for 60"):  # not silently one of them
        pose_url("ws://h:1/poses?fps=20", 60)
    with pytest.raises(ConfigError, match="fps must be"):
        pose_url("ws://h:1", 25)
    with pytest.raises(ConfigError, match="out of range"):
        pose_url("ws://127.0.0.1:99999/poses")
    with pytest.raises(ConfigError, match="characters no room name has"):
        pose_url("ws://h:1/poses/a b")
    with pytest.raises(ConfigError, match="different frame rates"):
        subscribe(["ws://a:1/poses?fps=20", "ws://b:1/poses?fps=60"])


async def test_an_answer_no_retry_can_change_is_not_retried(server_loaded, timeout):
    """A wrong token (401) or another protocol version ends the subscription at once with what to do; a missing
    room (404) is retried, since a publisher may create it."""
    import secrets

    token = secrets.token_urlsafe(24)
    async with running(server_loaded, Clock(RATE), subscriber_token=token) as server:
        sub = subscribe(server.url("/poses"), backoff_s=(0.01, 0.02))
        with pytest.raises(ConfigError, match="subscriber-token"):
            await asyncio.wait_for(anext(aiter(sub)), timeout)
        assert sub.connections == 0


@pytest.mark.slow
async def test_subscribe_yields_typed_frames_and_tries_the_next_url(server_loaded, song, timeout):
    clock = Clock(RATE)
    async with running(server_loaded, clock) as server:
        dead = "ws://127.0.0.1:9/poses"  # nothing listens there: the client moves on to the next URL
        sub = subscribe([dead, server.url("/poses")], 30, stop_on_end=True, backoff_s=(0.01, 0.05))
        frames: list[Frame] = []

        async def consume() -> None:
            async for f in sub:
                frames.append(f)

        task = asyncio.create_task(consume())
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        server.play(ReplaySource(song, clock))
        await asyncio.wait_for(task, 3 * timeout)
    assert sub.url is not None and sub.url.startswith(server.url("/poses")) and sub.status.state == "ended"
    assert len(frames) == 120 and sub.missed == 0 and all(f.missed == 0 for f in frames)
    f = frames[10]
    assert f.positions.shape == (21, 3) and f.positions.dtype == np.float32
    assert f.rotations.shape == (len(BONE_NAMES), 4) and f.hello.bone_names == BONE_NAMES
    assert np.allclose(np.linalg.norm(np.stack([g.rotations for g in frames]), axis=-1), 1, atol=1e-5)
    assert f.hello.fps == 30 and f.t == pytest.approx(10 / 30) and f.latency_s > -1
    assert np.array_equal(f.root, f.positions[f.hello.joint_names.index("pelvis")])


@pytest.mark.slow
async def test_missed_frames_are_counted_and_the_client_reconnects(server_loaded, song, timeout):
    clock = Clock(RATE)
    async with running(server_loaded, clock) as server:
        sub = subscribe(server.url("/poses"), 60, backoff_s=(0.01, 0.05))
        got: list[Frame] = []
        reconnected = asyncio.Event()
        group = server.default.groups[60]
        gone: list[int] = []  # seq of every frame the group published while we were disconnected
        three_gone = asyncio.Event()

        def tap(data: bytes, is_frame: bool) -> None:
            if is_frame and dropped.is_set() and not three_gone.is_set():
                gone.append(from_wire(data).seq)
                if len(gone) == 3:
                    three_gone.set()

        dropped = asyncio.Event()
        group.taps.append(tap)

        async def consume() -> None:
            async for f in sub:
                got.append(f)
                if len(got) == 5:
                    # the server drops us, and we come back only after three frames went out without us
                    # (this loop body holds the client's reconnect), so those frames are missed whatever
                    # the machine's speed
                    for s in list(group.subs):
                        s.close(1001, "test")
                    dropped.set()
                    await asyncio.wait_for(three_gone.wait(), timeout)
                if sub.reconnects >= 1 and len(got) > 10:
                    reconnected.set()
                    sub.close()

        task = asyncio.create_task(consume())
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        server.play(ReplaySource(np.tile(song, 3), clock))
        await asyncio.wait_for(reconnected.wait(), 3 * timeout)
        await asyncio.wait_for(task, timeout)
    seqs = np.array([f.seq for f in got])
    assert len(gone) == 3 and sub.missed == int(np.sum(np.diff(seqs) - 1)) >= 3
    assert sub.missed == sum(f.missed for f in got)
    assert not set(gone) & set(seqs.tolist())  # what went out while we were away never reached us
    assert sub.reconnects >= 1 and sub.connections == sub.reconnects + 1


# ---------------------------------------------------------------------------------------------- VMC
class OscReceiver(asyncio.DatagramProtocol):
    """Loopback UDP: every datagram parsed by python-osc into (bundle?, [(address, args)])."""

    def __init__(self) -> None:
        self.packets: list[tuple[bool, list[tuple[str, list[Any]]]]] = []
        self.changed = asyncio.Event()

    def datagram_received(self, data: bytes, addr: Any) -> None:
        msgs = [(m.message.address, list(m.message.params)) for m in OscPacket(data).messages]
        self.packets.append((OscBundle.dgram_is_bundle(data), msgs))
        self.changed.set()


def test_osc_encoding_is_what_python_osc_reads():
    m = OscMessage(osc_message("/VMC/Ext/Bone/Pos", "Hips", 1.5, -2.0, 0.25, 0.0, 0.0, 0.0, 1.0))
    assert m.address == "/VMC/Ext/Bone/Pos" and m.params == ["Hips", 1.5, -2.0, 0.25, 0.0, 0.0, 0.0, 1.0]
    assert OscMessage(osc_message("/VMC/Ext/OK", 1)).params == [1]
    b = OscBundle(osc_bundle([osc_message("/a", "xyz"), osc_message("/b", 0.5)]))
    assert [c.address for c in b] == ["/a", "/b"] and b.num_contents == 2


@pytest.mark.slow
async def test_vmc_bridge_sends_every_bone_every_frame(server_loaded, song, timeout):
    loop = asyncio.get_running_loop()
    transport, rx = await loop.create_datagram_endpoint(OscReceiver, local_addr=("127.0.0.1", 0))
    port = transport.get_extra_info("sockname")[1]
    clock = Clock(RATE)
    try:
        async with running(server_loaded, clock) as server:
            sub = subscribe(server.url("/poses"), 20, stop_on_end=True)
            bridge = asyncio.create_task(run_bridge(sub, "127.0.0.1", port))
            await asyncio.wait_for(server.wait_subscribers(1), timeout)
            server.play(ReplaySource(song, clock))
            sent = await asyncio.wait_for(bridge, 3 * timeout)
            while len(rx.packets) < sent:
                rx.changed.clear()
                await asyncio.wait_for(rx.changed.wait(), timeout)
    finally:
        transport.close()
    assert sent == 80 and len(rx.packets) == sent
    unity = {n[:1].upper() + n[1:] for n in BONE_NAMES}
    assert {"Hips", "Spine", "Chest", "Neck", "Head", "LeftUpperArm", "RightLowerLeg", "LeftFoot"} <= unity
    times = []
    for is_bundle, msgs in rx.packets:
        assert is_bundle
        addrs = [a for a, _ in msgs]
        assert addrs[:3] == ["/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Root/Pos"]
        bones = {args[0]: args[1:] for a, args in msgs if a == "/VMC/Ext/Bone/Pos"}
        assert set(bones) == unity and addrs.count("/VMC/Ext/Bone/Pos") == len(unity)
        for vals in bones.values():
            assert len(vals) == 7 and abs(np.linalg.norm(vals[3:]) - 1) < 1e-5  # position, unit quaternion
        root = msgs[2][1]
        assert root[0] == "root" and np.isfinite(root[1:]).all()
        times.append(msgs[1][1][0])
    assert np.all(np.diff(times) >= 0)


def _frame_of(hello: Hello, positions: np.ndarray, rotations: np.ndarray) -> Frame:
    return Frame(seq=0, t=0.0, frame=0, stream=1, sent=0.0, received=0.0, positions=positions.astype(np.float32),
                 rotations=rotations.astype(np.float32), beat=False, music_beat=False, missed=0, hello=hello, url="")


def test_vmc_handedness_on_a_known_pose(server_loaded):
    """The dancer turned to face +x with the left arm hanging down: in Unity (left-handed, x right, z forward)
    the left arm rests along -x and must end up pointing down, the facing must become -x, and each bone's
    Unity rotation must equal the mirror of the right-handed one."""
    from stream.net.server import library_rig, rest_offsets

    rig = library_rig(server_loaded)
    sk = server_loaded.library.skeleton
    hello = Hello(fps=20, joint_names=sk.joint_names, parents=sk.parents, rest_offsets=rest_offsets(server_loaded),
                  latency_s=0.0, state="streaming", bone_names=rig.bone_names, bone_parents=rig.bone_parents,
                  bone_rest=rig.rest_heads.astype(np.float32), floor_y=rig.floor_y)
    turn = Rotation.from_euler("y", 90, degrees=True)  # +z (forward) to +x: the dancer faces +x
    down = Rotation.from_euler("z", -90, degrees=True)  # the left upper arm from +x (out) to -y (down)
    q = np.tile([0.0, 0.0, 0.0, 1.0], (len(BONE_NAMES), 1))
    q[0], q[BONE_NAMES.index("leftUpperArm")] = turn.as_quat(), down.as_quat()
    root = rig.rest_heads[0] + [0.5, rig.floor_y, 0.25]
    world, _ = forward_kinematics(rig, q[None], root[None])
    solved = solve_rotations(rig, world)[0]
    assert np.allclose(np.abs(np.sum(solved * q, -1)), 1, atol=1e-5)  # the solver finds the pose again
    msgs = OscBundle(VmcEncoder(hello).bundle(_frame_of(hello, world[0], solved), 1.0))
    bones = {m.params[0]: np.array(m.params[1:]) for m in msgs if m.address == "/VMC/Ext/Bone/Pos"}
    rootmsg = next(m for m in msgs if m.address == "/VMC/Ext/Root/Pos")
    assert np.allclose(rootmsg.params[1:4], [-0.5, 0.0, 0.25], atol=1e-5)  # x mirrored, feet on Unity's floor

    def unity_apply(qu: np.ndarray, v: np.ndarray) -> np.ndarray:  # Unity's q * v: the same quaternion algebra
        return Rotation.from_quat(qu).apply(v)

    hips, arm = bones["Hips"][3:], bones["LeftUpperArm"][3:]
    assert np.allclose(unity_apply(hips, [0, 0, 1]), [-1, 0, 0], atol=1e-5)  # Unity forward -> Unity -x
    assert np.allclose(unity_apply(arm, [-1, 0, 0]), [0, -1, 0], atol=1e-5)  # the left arm (-x in Unity) hangs
    assert np.allclose(bones["LeftUpperArm"][:3], to_unity_position(rig.rest_offsets()[6]), atol=1e-6)
    assert bones["LeftUpperArm"][0] < 0  # the left shoulder lies at Unity -x
    m = np.diag([-1.0, 1.0, 1.0])
    for name, b in zip(BONE_NAMES, range(len(BONE_NAMES)), strict=True):
        r = Rotation.from_quat(solved[b]).as_matrix()
        ru = Rotation.from_quat(bones[name[:1].upper() + name[1:]][3:]).as_matrix()
        assert np.allclose(ru, m @ r @ m, atol=1e-5), name
    assert np.allclose(to_unity_rotation([0.1, 0.2, 0.3, 0.9]), [0.1, -0.2, -0.3, 0.9])


# ---------------------------------------------------------------------------------------------- recorder
def _read_bvh_independently(text: str) -> tuple[list[str], np.ndarray]:
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "engine" / "motion" / "test_bvh.py"
    spec = importlib.util.spec_from_file_location("bvh_reference_reader", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.independent_read(text)


@pytest.mark.slow
async def test_recorder_writes_bvh_and_npz_that_read_back(server_loaded, song, tmp_path, timeout):
    clock = Clock(RATE)
    async with running(server_loaded, clock) as server:
        sub1 = subscribe(server.url("/poses"), 30)
        sub2 = subscribe(server.url("/poses"), 20)
        rec_all = asyncio.create_task(record(sub1))
        rec_2s = asyncio.create_task(record(sub2, seconds=2.0))
        await asyncio.wait_for(server.wait_subscribers(2), timeout)
        server.play(ReplaySource(song, clock))
        full, part = await asyncio.wait_for(asyncio.gather(rec_all, rec_2s), 3 * timeout)
    assert full.n_frames == 120 and full.missed == 0 and part.n_frames == 40
    bvh = save(full, tmp_path / "dance.bvh")
    names, back = _read_bvh_independently(bvh.read_text())
    sk = server_loaded.library.skeleton
    order = [names.index(n) for n in sk.joint_names]
    assert back.shape[0] == full.n_frames
    assert np.abs(back[:, order] - full.positions).max() < 1e-3  # within 1 mm
    npz = save(part, tmp_path / "part.npz")
    with np.load(npz) as z:
        meta = json.loads(str(z["meta"]))
        assert z["positions"].shape == (40, 21, 3) and z["rotations"].shape == (40, len(BONE_NAMES), 4)
        assert np.allclose(z["t"], np.arange(40) / 20) and meta["bone_names"] == list(BONE_NAMES)
        assert meta["joint_names"] == list(sk.joint_names) and meta["fps"] == 20


def test_recorder_fills_missed_frames():
    hello = Hello(fps=20, joint_names=("a", "b"), parents=(-1, 0), rest_offsets=np.zeros((2, 3), np.float32),
                  latency_s=0.0, state="streaming")
    frames = []
    for i in (0, 1, 4, 5):
        pos = np.full((2, 3), float(i), np.float32)
        frames.append(Frame(seq=100 + i, t=i / 20, frame=i, stream=1, sent=0.0, received=0.0, positions=pos,
                            rotations=np.tile(np.float32([0, 0, 0, 1]), (1, 1)), beat=False, music_beat=False,
                            missed=0, hello=hello, url=""))
    rec = assemble(frames)
    assert rec.n_frames == 6 and rec.missed == 2 and list(rec.received) == [True, True, False, False, True, True]
    assert np.allclose(rec.positions[:, 0, 0], np.arange(6))
    assert isinstance(Subscription("ws://x:1", 20), Subscription)


async def test_a_reconnect_to_the_same_stream_is_a_gap_in_the_recording_not_its_end():
    """Every connection decodes its own hello: the recording goes on across a reconnect (the frames between filled
    in) and ends at another stream or another rig."""

    def hello(joints: tuple[str, ...] = ("a", "b")) -> Hello:
        return Hello(fps=20, joint_names=joints, parents=(-1, 0), rest_offsets=np.zeros((2, 3), np.float32),
                     latency_s=0.0, state="streaming")

    def frame(i: int, h: Hello, stream: int = 1) -> Frame:
        return Frame(seq=i, t=i / 20, frame=i, stream=stream, sent=0.0, received=0.0,
                     positions=np.full((2, 3), float(i), np.float32), rotations=np.zeros((0, 4), np.float32),
                     beat=False, music_beat=False, missed=0, hello=h, url="")

    class Replayed:  # what record() uses of a Subscription
        fps, stop_on_end = 20, False

        def __init__(self, frames: list[Frame]) -> None:
            self.frames = frames

        def close(self) -> None:
            pass

        async def __aiter__(self):
            for f in self.frames:
                yield f

    first, again = hello(), hello()  # the hello of the first connection, and of the reconnect
    rec = await record(Replayed([frame(i, first) for i in range(10)] + [frame(i, again) for i in range(14, 30)]),
                       seconds=1.0)  # type: ignore[arg-type]
    assert rec.n_frames == 20 and rec.missed == 4 and not rec.received[10:14].any()
    other_stream = [frame(i, first) for i in range(5)] + [frame(i, first, stream=2) for i in range(5, 9)]
    assert (await record(Replayed(other_stream))).n_frames == 5  # type: ignore[arg-type]
    other_rig = [frame(i, first) for i in range(5)] + [frame(i, hello(("a", "c"))) for i in range(5, 9)]
    assert (await record(Replayed(other_rig))).n_frames == 5  # type: ignore[arg-type]


def test_vmc_target_addresses():
    from clients.cli import host_port

    assert host_port("192.0.2.1:39540") == ("192.0.2.1", 39540)
    assert host_port("localhost") == ("localhost", 39539)
    assert host_port("[::1]:9000") == ("::1", 9000) and host_port("::1") == ("::1", 39539)
    assert host_port(":5000") == ("127.0.0.1", 5000)


def test_record_command_refuses_unknown_formats(capsys):
    from stream.cli.main import main

    assert main(["record", "ws://127.0.0.1:9/poses", "-o", "out.txt"]) == 2
    assert "give a .bvh or .npz" in capsys.readouterr().err
