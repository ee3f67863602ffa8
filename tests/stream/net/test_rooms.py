"""Rooms: several performances in one server, each with its own source and engine; started and stopped
while the others run; rooms made on demand by publishers."""

from __future__ import annotations

import asyncio
import json
import secrets

import numpy as np
import pytest
from conftest import http_get
from test_server import RATE, collect, poses, running, states
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from engine.errors import ConfigError
from engine.wire import Hello, Pose, Status, from_wire
from stream.cli.serve import room_arg
from stream.live.clock import Clock
from stream.live.sources import ReplaySource
from stream.net.publisher import WebSocketSink
from stream.net.urls import DEFAULT_ROOM, check_room_name

pytestmark = pytest.mark.slow


def test_room_names_and_the_room_argument():
    for ok in ("stage-1", "A_b", "x" * 64):
        assert check_room_name(ok) == ok
    for bad in ("", "a.b", "a b", "x" * 65, "../x", "a*", "a>"):
        with pytest.raises(ConfigError):
            check_room_name(bad)
    assert room_arg("main=replay:song.ogg") == ("main", "replay", "song.ogg")
    assert room_arg("b=mic") == ("b", "mic", "") and room_arg("b=mic:2") == ("b", "mic", "2")
    assert room_arg("c=ingest") == ("c", "ingest", "")
    import argparse

    for bad in ("nosource", "a.b=ingest", f"{DEFAULT_ROOM}=ingest", "a=replay", "a=tape:x", "a=ingest:x"):
        with pytest.raises(argparse.ArgumentTypeError):
            room_arg(bad)


async def test_two_rooms_dance_apart_and_one_stops_while_the_other_runs(server_loaded, server_song, timeout):
    clock = Clock(RATE)
    events: list[tuple[str, bool]] = []
    async with running(server_loaded, clock) as server:
        server.room_listeners.append(lambda room, added: events.append((room.name, added)))
        other = np.ascontiguousarray(server_song[::-1])  # a different piece of music
        room = await server.add_room("stage-b", source=ReplaySource(other, clock, loop=True))
        assert events == [("stage-b", True)] and room.warm_up_s > 0
        with pytest.raises(ConfigError, match="already exists"):
            await server.add_room("stage-b")
        a = asyncio.create_task(collect(server.url("/poses?fps=20")))
        b_ws = await connect(server.url("/poses/stage-b?fps=20"), compression=None)
        hello_b = from_wire(await asyncio.wait_for(b_ws.recv(), timeout))
        assert isinstance(hello_b, Hello) and hello_b.source == "replay"
        await asyncio.wait_for(server.wait_subscribers(2), timeout)
        server.play(ReplaySource(server_song, clock))
        b_frames: list[Pose] = []
        while len(b_frames) < 160:  # 8 s: quiet first seconds of two songs may dance alike
            msg = from_wire(await asyncio.wait_for(b_ws.recv(), timeout))
            if isinstance(msg, Pose):
                b_frames.append(msg)
        code, _, body = await http_get(server.port, "/rooms")
        listing = json.loads(body)
        assert code == 200 and set(listing) == {DEFAULT_ROOM, "stage-b"}
        assert listing["stage-b"]["subscribers"] == 1 and listing["stage-b"]["state"] == "streaming"
        await server.remove_room("stage-b")  # the default room goes on
        assert events[-1] == ("stage-b", False)
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                await asyncio.wait_for(b_ws.recv(), timeout)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
        with pytest.raises(InvalidStatus) as gone:
            async with connect(server.url("/poses/stage-b?fps=20")):
                pass
        assert gone.value.response.status_code == 404
        msgs_a = await asyncio.wait_for(a, 4 * timeout)
    assert states(msgs_a)[0] == "started" and states(msgs_a)[-1] == "ended"
    pa = poses(msgs_a)
    assert [p.frame for p in pa] == list(range(len(pa)))  # the default room lost nothing
    n = min(len(pa), len(b_frames))
    assert not np.allclose(np.stack([p.positions for p in pa[:n]]), np.stack([p.positions for p in b_frames[:n]]))
    with pytest.raises(ConfigError):
        await server.remove_room(DEFAULT_ROOM)


async def test_unknown_rooms_and_paths_are_refused(server_loaded, timeout):
    async with running(server_loaded, Clock(RATE), warm_up=False) as server:
        for path, code in (("/poses/nope?fps=20", 404), ("/poses/a/b?fps=20", 404), ("/ingest/nope", 404),
                           ("/ingest", 403)):
            with pytest.raises(InvalidStatus) as refused:
                async with connect(server.url(path)):
                    pass
            assert refused.value.response.status_code == code, path
        code, _, _ = await http_get(server.port, "/audio/nope")
        assert code == 404


async def test_a_publisher_makes_its_room_on_demand_up_to_the_limit(server_loaded, server_song, timeout):
    token = secrets.token_urlsafe(24)
    async with running(server_loaded, Clock(RATE), rooms_on_demand=True, max_rooms=2, token=token) as server:
        sink = WebSocketSink(server.url("/ingest/stage-c"), token=token)
        await sink.begin("test", 24_000, 1)
        assert "stage-c" in server.rooms and server.rooms["stage-c"].on_demand
        watcher = asyncio.create_task(collect(server.url("/poses/stage-c?fps=20")))
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        await sink.feed(server_song[: 4 * 24_000])
        await sink.end()
        msgs = await asyncio.wait_for(watcher, 3 * timeout)
        assert isinstance(msgs[0], Hello) and any(isinstance(m, Status) and m.state == "ended" for m in msgs)
        assert len(poses(msgs)) == 80  # 4 s at 20 fps
        with pytest.raises(InvalidStatus) as full:  # the default room and stage-c: no third
            async with connect(server.url("/ingest/stage-d"), additional_headers={"Authorization": f"Bearer {token}"}):
                pass
        assert full.value.response.status_code == 404
        with pytest.raises(InvalidStatus) as unauth:
            async with connect(server.url("/ingest/stage-e")):
                pass
        assert unauth.value.response.status_code == 401 and "stage-e" not in server.rooms


async def test_a_room_made_on_demand_closes_when_its_publisher_has_gone(server_loaded, server_song, timeout):
    async with running(server_loaded, Clock(RATE), rooms_on_demand=True, room_idle_s=0.05, warm_up=False) as server:
        removed = asyncio.Event()
        server.room_listeners.append(lambda room, added: removed.set() if not added else None)
        sink = WebSocketSink(server.url("/ingest/pop-up"))
        await sink.begin("test", 24_000, 1)
        watcher = await connect(server.url("/poses/pop-up?fps=20"), compression=None)
        await sink.feed(server_song[: 2 * 24_000])
        await sink.end()
        await asyncio.wait_for(removed.wait(), 3 * timeout)
        assert "pop-up" not in server.rooms and DEFAULT_ROOM in server.rooms
        msgs = []
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                msgs.append(from_wire(await asyncio.wait_for(watcher.recv(), timeout)))
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
        assert [m.state for m in msgs if isinstance(m, Status)][-1] == "ended"  # it played out first
        assert len([m for m in msgs if isinstance(m, Pose)]) == 40


async def test_a_publisher_that_comes_back_cancels_its_rooms_close(server_loaded, server_song, timeout):
    """Each publisher that leaves starts the room's idle deadline; one that connects before it cancels it, so the
    room closes ``room_idle_s`` after the *last* publisher left, not the first."""
    async with running(server_loaded, Clock(RATE), rooms_on_demand=True, room_idle_s=3600.0, warm_up=False) as server:
        deadlines: asyncio.Queue[asyncio.Task[None]] = asyncio.Queue()
        retire = server._retire_when_idle

        async def spy(room):  # every deadline the server starts, as its task
            task = asyncio.current_task()
            assert task is not None
            deadlines.put_nowait(task)
            await retire(room)

        server._retire_when_idle = spy  # type: ignore[method-assign]
        url = server.url("/ingest/pop-up")
        first = WebSocketSink(url)
        await first.begin("a", 24_000, 1)
        await first.feed(server_song[:24_000])
        await first.end()
        left = await asyncio.wait_for(deadlines.get(), timeout)
        again = WebSocketSink(url)
        await again.begin("b", 24_000, 1)
        await asyncio.wait_for(asyncio.gather(left, return_exceptions=True), timeout)
        assert left.cancelled() and "pop-up" in server.rooms
        await again.feed(server_song[:24_000])
        await again.end()
        second = await asyncio.wait_for(deadlines.get(), timeout)
        assert second is not left and not second.done() and deadlines.empty()
        assert server.rooms["pop-up"].on_demand


async def test_a_bad_room_name_on_ingest_is_refused_before_the_upgrade(server_loaded, timeout):
    async with running(server_loaded, Clock(RATE), rooms_on_demand=True, warm_up=False) as server:
        for bad in ("a.b", "x" * 65):
            with pytest.raises(InvalidStatus) as refused:
                async with connect(server.url(f"/ingest/{bad}")):
                    pass
            assert refused.value.response.status_code == 400, bad
            assert b"bad room name" in refused.value.response.body and bad not in server.rooms
