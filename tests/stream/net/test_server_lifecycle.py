"""Slow subscribers, graceful shutdown (in process and by signal to `choreograph serve`)."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from conftest import closes_observed, serve_poses_url
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from engine.choreography.choreographer import EngineConfig
from engine.wire import Hello, Pose, from_wire
from stream.live.clock import Clock
from stream.live.sources import ReplaySource
from stream.net.config import ServerConfig
from stream.net.server import ChoreoServer

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[3]


async def test_a_stalled_subscriber_is_dropped_and_never_slows_a_live_one(server_loaded, server_song, timeout):
    """A client that stops reading is closed with 1008 once it made no progress for stall_s while frames
    waited; a live client beside it misses no frame. The stall is a quarter of a timeout unit (2.5 s, scaled
    with CHOREO_TEST_TIMEOUT_SCALE), far beyond any pause a busy machine gives a client that reads, and the
    song loops until the stalled one is gone, so no race between the song's end and the stall decides it."""
    clock = Clock(8.0)
    cfg = ServerConfig(port=0, latency_s=0.0, stall_s=timeout / 4, sndbuf=8192, warm_up=False,
                       close_timeout_s=3 * timeout, queue_frames=4096)
    server = ChoreoServer(server_loaded, EngineConfig(), cfg, clock)
    await server.start()
    try:
        # a client that stops reading: small receive buffer, and websockets stops reading after one message
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connecting: a small TCP window
        sock.connect(("127.0.0.1", server.port))
        stalled = await connect(server.url("/poses?fps=60"), sock=sock, max_queue=1, compression=None)
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        codes, dropped = closes_observed(list(server.default.groups[60].subs))
        live: list = []

        async def live_client() -> None:
            async with connect(server.url("/poses?fps=20"), compression=None) as ws:
                async for data in ws:
                    live.append(from_wire(data))

        task = asyncio.create_task(live_client())
        await asyncio.wait_for(server.wait_subscribers(2), timeout)
        server.play(ReplaySource(server_song, clock, loop=True))
        await asyncio.wait_for(dropped.wait(), 3 * timeout)
        health = server.health()
        with pytest.raises(ConnectionClosed) as closed:
            while True:  # what the stalled client had buffered, then the server's close
                await asyncio.wait_for(stalled.recv(), timeout)
    finally:
        await server.stop()
    await asyncio.wait_for(asyncio.gather(task, return_exceptions=True), timeout)
    frames = [m for m in live if isinstance(m, Pose)]
    assert len(frames) > 20 and np.all(np.diff([p.seq for p in frames]) == 1)  # the live one missed nothing
    assert [p.frame for p in frames] == list(range(len(frames)))
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008 and codes == [1008]
    assert health["subscribers_closed_stalled"] == 1  # only the stalled one


async def test_stop_closes_every_subscriber_with_1001(server_loaded, server_song, timeout):
    clock = Clock(4.0)
    server = ChoreoServer(server_loaded, EngineConfig(), ServerConfig(port=0, warm_up=False), clock)
    await server.start()
    first_pose = [asyncio.Event(), asyncio.Event()]

    async def client(i: int) -> int | None:
        try:
            async with connect(server.url(f"/poses?fps={(20, 60)[i]}"), compression=None) as ws:
                async for data in ws:
                    if isinstance(from_wire(data), Pose):
                        first_pose[i].set()
        except ConnectionClosed as exc:
            return exc.rcvd.code if exc.rcvd else None
        return ws.close_code

    tasks = [asyncio.create_task(client(i)) for i in range(2)]
    await asyncio.wait_for(server.wait_subscribers(2), timeout)
    play = server.play(ReplaySource(server_song, clock, loop=True))
    for ev in first_pose:
        await asyncio.wait_for(ev.wait(), timeout)
    await asyncio.wait_for(server.stop(), timeout)
    codes = await asyncio.wait_for(asyncio.gather(*tasks), timeout)
    assert codes == [1001, 1001]
    assert play.done() and server.stopped.is_set() and server.state == "stopping"
    with pytest.raises(OSError):
        await asyncio.open_connection("127.0.0.1", server.port)


async def test_serve_command_prints_where_to_connect_and_exits_cleanly_on_sigint(server_loaded, server_song,
                                                                                tmp_path, timeout):
    song = tmp_path / "song.wav"
    sf.write(song, server_song, 24_000, subtype="FLOAT")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "stream.cli", "serve", "--replay", str(song), "--loop", "--port", "0",
        "--models", str(server_loaded.models_path), "--k", "64", cwd=REPO, env=env,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    assert proc.stdout is not None
    try:
        lines, url = await serve_poses_url(proc.stdout, 6 * timeout)
        assert lines[0].startswith("choreograph serve: ready")
        assert url.startswith("ws://127.0.0.1:") and url.endswith("/poses?fps=20")
        async with connect(url, compression=None) as ws:
            assert isinstance(from_wire(await asyncio.wait_for(ws.recv(), timeout)), Hello)
            while not isinstance(from_wire(await asyncio.wait_for(ws.recv(), timeout)), Pose):
                pass
            proc.send_signal(signal.SIGINT)
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    await asyncio.wait_for(ws.recv(), timeout)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
        rc = await asyncio.wait_for(proc.wait(), 2 * timeout)
        out = (await proc.stdout.read()).decode()
        assert rc == 0 and "stopped" in out
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


async def test_a_replay_that_ends_leaves_the_other_rooms_serving(server_loaded, server_song, tmp_path, timeout):
    """`serve --replay FILE --room b=ingest`: the file's end ends the default room's stream, not the server."""
    song = tmp_path / "song.wav"
    sf.write(song, server_song[: 3 * 24_000], 24_000, subtype="FLOAT")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "stream.cli", "serve", "--replay", str(song), "--room", "b=ingest", "--port", "0",
        "--models", str(server_loaded.models_path), "--k", "64", cwd=REPO, env=env,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    assert proc.stdout is not None
    try:
        await serve_poses_url(proc.stdout, 6 * timeout)
        while b"replay   ended" not in (line := await asyncio.wait_for(proc.stdout.readline(), 6 * timeout)):
            assert line, "serve exited before saying the other rooms go on"
        assert proc.returncode is None
        proc.send_signal(signal.SIGINT)
        rc = await asyncio.wait_for(proc.wait(), 2 * timeout)
        assert rc == 0 and "stopped" in (await proc.stdout.read()).decode()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
