"""The operator's hand: a room's mode (auto, dance, idle) changed while it streams, guarded by the publisher
token, taken by the next node, with no frame lost; what the room hears in every frame, /healthz and /metrics."""

from __future__ import annotations

import asyncio
import json
import secrets

import numpy as np
import pytest
from conftest import http_get, http_post
from websockets.asyncio.client import connect

from engine.choreography.choreographer import EngineConfig
from engine.config import RATES
from engine.wire import Hello, Pose, Status, from_wire
from stream.live.clock import Clock
from stream.live.sources import ReplaySource
from stream.net.config import ServerConfig
from stream.net.server import ChoreoServer

pytestmark = pytest.mark.slow
RATE = 4.0  # the test clock runs 4x faster than real time


async def test_mode_change_while_streaming(server_loaded, server_song, timeout):
    token = secrets.token_urlsafe(24)
    clock = Clock(RATE)
    server = ChoreoServer(server_loaded, EngineConfig(mode="dance"),
                          ServerConfig(port=0, queue_frames=4096, token=token), clock)
    await server.start()
    try:
        room = server.default
        assert room.chor.idle is not None, "the default library has idle motion"
        frames: list[Pose] = []
        changes: list[tuple[float, str]] = []  # (music time when the POST answered, mode)
        async with connect(server.url("/poses?fps=20"), compression=None, max_size=None) as ws:
            hello = from_wire(await asyncio.wait_for(ws.recv(), timeout))
            assert isinstance(hello, Hello) and hello.mode == "dance"
            await asyncio.wait_for(server.wait_subscribers(1), timeout)
            server.play(ReplaySource(server_song, clock))
            while True:
                msg = from_wire(await asyncio.wait_for(ws.recv(), timeout))
                if isinstance(msg, Status) and msg.state in ("ended", "lost"):
                    break
                if not isinstance(msg, Pose):
                    continue
                frames.append(msg)
                want = "idle" if not changes and msg.t >= 3.0 else "dance" if len(changes) == 1 and msg.t >= 7.0 \
                    else None
                if want is None:
                    continue
                # refused without the token or for an unknown mode: nothing changes
                assert (await http_post(server.port, f"/rooms/default/mode?mode={want}"))[0] == 401
                code, body = await http_post(server.port, "/rooms/default/mode?mode=party", token)
                assert code == 400 and "auto, dance, idle" in body
                code, body = await http_post(server.port, f"/rooms/default/mode?mode={want}", token)
                assert code == 200 and json.loads(body)["mode"] == want
                changes.append((room.pipeline.music_time(), want))
                if want == "idle":
                    code, _, text = await http_get(server.port, "/metrics")
                    assert 'choreograph_room_mode{room="default",mode="idle"} 1' in text
                    assert 'choreograph_room_dancing{room="default"}' in text
        code, _, body = await http_get(server.port, "/rooms/default/mode")
        assert code == 200 and json.loads(body)["mode"] == "dance"
        health = json.loads((await http_get(server.port, "/healthz"))[2])
        assert health["mode"] == "dance" and health["hearing"] in ("music", "speech", "quiet")
        assert sum(health["seconds_heard"].values()) == -(-len(frames) // RATES.motion_fps)
    finally:
        await server.stop()
    assert [f.frame for f in frames] == list(range(len(frames)))  # no frame lost or repeated
    assert all(b.seq == a.seq + 1 for a, b in zip(frames, frames[1:], strict=False))
    (t_idle, _), (t_dance, _) = changes
    # within one node of the change (the engine decides each second lead_s before it plays, at latency 0)
    late = 1.0 + server.cfg.lead_s + 1e-6
    idle = [f for f in frames if t_idle + late <= f.t < t_dance]
    assert idle and not any(f.dancing for f in idle)
    assert all(f.dancing for f in frames if f.t < t_idle)
    assert all(f.dancing for f in frames if f.t >= t_dance + late)


async def test_mode_endpoint_refusals(server_loaded, timeout):
    token = secrets.token_urlsafe(24)
    server = ChoreoServer(server_loaded, EngineConfig(), ServerConfig(port=0, token=token), Clock())
    await server.start()
    try:
        code, _, body = await http_get(server.port, "/rooms/default/mode")
        doc = json.loads(body)
        assert code == 200 and doc["mode"] == "auto" and doc["listener"] is True
        assert (await http_post(server.port, "/rooms/default/mode?mode=idle"))[0] == 401
        assert (await http_post(server.port, "/rooms/nowhere/mode?mode=idle", token))[0] == 404
        assert (await http_post(server.port, "/rooms/default/mode", token))[0] == 400
        assert server.default.pipeline.dancer.mode == "auto"
        assert server.refused["unauthorized"] == 1
    finally:
        await server.stop()


async def test_a_room_starts_with_its_own_mode(server_loaded, timeout):
    """`serve --room-mode NAME=MODE`: add_room(mode=...); the others keep the server's."""
    from engine.errors import ConfigError

    server = ChoreoServer(server_loaded, EngineConfig(), ServerConfig(port=0), Clock(RATE))
    await server.start()
    try:
        room = await asyncio.wait_for(server.add_room("stage-b", ingest=True, mode="idle"), timeout)
        assert room.listening_health()["mode"] == "idle"
        assert server.default.listening_health()["mode"] == "auto"
        with pytest.raises(ConfigError, match="unknown mode"):
            await asyncio.wait_for(server.add_room("stage-c", ingest=True, mode="party"), timeout)
        assert "stage-c" not in server.rooms
    finally:
        await server.stop()


async def test_the_stream_idles_through_room_noise_and_dances_to_the_song(server_loaded, server_song, timeout):
    """auto at full latency: 6 s of a quiet room (-60 dBFS noise) and then the song; the frames say what was heard,
    the quiet seconds idle (calm), the song's dance (after its first second)."""
    from engine.config import FULL_LATENCY_S
    from engine.evaluation.soundscape import quiet_sound

    rng = np.random.default_rng(0)
    quiet_s = 6.0
    audio = np.concatenate([quiet_sound("room", quiet_s, rng, -60.0), server_song[: 8 * RATES.sample_rate]])
    clock = Clock(8.0)
    server = ChoreoServer(server_loaded, EngineConfig(), ServerConfig(port=0, queue_frames=4096,
                                                                      latency_s=FULL_LATENCY_S), clock)
    await server.start()
    frames: list[Pose] = []
    try:
        async with connect(server.url("/poses?fps=20"), compression=None, max_size=None) as ws:
            await asyncio.wait_for(server.wait_subscribers(1), timeout)
            server.play(ReplaySource(audio, clock))
            while True:
                msg = from_wire(await asyncio.wait_for(ws.recv(), timeout))
                if isinstance(msg, Status) and msg.state in ("ended", "lost"):
                    break
                if isinstance(msg, Pose):
                    frames.append(msg)
    finally:
        await server.stop()
    quiet = [f for f in frames if f.t < quiet_s - 1.0]
    song = [f for f in frames if f.t >= quiet_s + 1.0]
    assert quiet and song
    assert not any(f.dancing for f in quiet) and all(f.hearing == "quiet" for f in quiet)
    assert np.mean([f.dancing for f in song]) >= 0.9 and np.mean([f.hearing == "music" for f in song]) >= 0.9
    pos = np.stack([f.positions for f in frames])
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=2).mean(axis=1) * RATES.motion_fps
    t = np.array([f.t for f in frames[1:]])
    assert speed[(t > 2.0) & (t < quiet_s - 1.0)].mean() < 0.25 * speed[t > quiet_s + 2.0].mean()


def test_room_mode_argument() -> None:
    import argparse

    from stream.cli.serve import room_mode_arg

    assert room_mode_arg("stage-b=dance") == ("stage-b", "dance")
    assert room_mode_arg("default=Idle") == ("default", "idle")
    for bad in ("stage-b", "stage-b=", "stage-b=party", "bad name=auto"):
        with pytest.raises(argparse.ArgumentTypeError):
            room_mode_arg(bad)
