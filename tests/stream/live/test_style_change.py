"""A room's style changed while it streams: the publisher token guards it, the next hop takes it, no frame is lost."""

from __future__ import annotations

import asyncio
import json
import secrets

import pytest
from conftest import http_get, http_post

from engine.choreography.choreographer import EngineConfig
from engine.choreography.styles import library_styles
from engine.wire import Pose, Status, from_wire
from stream.live.clock import Clock
from stream.live.sources import ReplaySource
from stream.net.config import ServerConfig
from stream.net.server import ChoreoServer

pytestmark = pytest.mark.slow
RATE = 4.0  # the test clock runs 4x faster than real time


def two_styles(index) -> tuple[str, str]:
    """Two settings of this library whose clips do not overlap: the two families, else two genres."""
    styles = library_styles(index.genre, index.family)
    fams = [s for s in styles if s in ("ballroom", "street")]
    if len(fams) == 2:
        return fams[0], fams[1]
    genres = [s for s in styles[1:] if s not in fams]
    return genres[0], genres[1]


def allowed(index, style: str) -> set[int]:
    return {c for c in range(index.n_clips) if style in (index.genre[c], index.family[c])}


async def test_style_change_while_streaming(server_loaded, server_song, timeout):
    index = server_loaded.index
    first, second = two_styles(index)
    token = secrets.token_urlsafe(24)
    clock = Clock(RATE)
    server = ChoreoServer(server_loaded, EngineConfig(style=first),
                          ServerConfig(port=0, queue_frames=4096, token=token), clock)
    await server.start()
    try:
        room = server.default
        chosen: list[tuple[int, int]] = []  # (second, clip) of every node the engine chose
        step = room.chor.step

        def recording_step(*args, **kw):
            node = step(*args, **kw)
            chosen.append((node.t, node.clip))
            return node

        room.chor.step = recording_step  # type: ignore[method-assign]
        boundary: list[int] = []  # how many nodes were chosen when the engine thread applied the change
        set_style = room.chor.set_style

        def recording_set_style(style):
            boundary.append(len(chosen))
            return set_style(style)

        room.chor.set_style = recording_set_style  # type: ignore[method-assign]
        code, _, body = await http_get(server.port, "/healthz")
        assert code == 200 and json.loads(body)["rooms"]["default"]["style"] == first

        from websockets.asyncio.client import connect

        frames: list[Pose] = []
        changed_at: float | None = None
        async with connect(server.url("/poses?fps=20"), compression=None, max_size=None) as ws:
            await asyncio.wait_for(server.wait_subscribers(1), timeout)
            server.play(ReplaySource(server_song, clock))
            while True:
                msg = from_wire(await asyncio.wait_for(ws.recv(), timeout))
                if isinstance(msg, Status) and msg.state in ("ended", "lost"):
                    break
                if not isinstance(msg, Pose):
                    continue
                frames.append(msg)
                if changed_at is None and msg.t >= 3.0:
                    # without the token: refused, nothing changes
                    assert (await http_post(server.port, f"/rooms/default/style?style={second}"))[0] == 401
                    assert (await http_post(server.port, "/rooms/default/style?style=no-such-dance", token))[0] == 400
                    assert room.chor.style_label == first
                    code, body = await http_post(server.port, f"/rooms/default/style?style={second}", token)
                    assert code == 200 and json.loads(body)["style"] == second
                    changed_at = room.pipeline.music_time()
        assert changed_at is not None
        code, _, body = await http_get(server.port, "/healthz")
        assert json.loads(body)["style"] == second
    finally:
        await server.stop()
    # no gap: one stream, consecutive seq and frames
    assert [f.frame for f in frames] == list(range(len(frames)))
    assert all(b.seq == a.seq + 1 for a, b in zip(frames, frames[1:], strict=False))
    assert len(boundary) == 1
    before, after = chosen[: boundary[0]], chosen[boundary[0]:]
    assert before and after
    assert all(c in allowed(index, first) for _, c in before)
    assert all(c in allowed(index, second) for _, c in after)
    # effect within 2 s of stream time: the first node of the new style plays at most 2 s after the change
    first_new = after[0][0] + server.cfg.latency_s
    assert first_new - changed_at <= 2.0


async def test_style_endpoint_refusals(server_loaded, timeout):
    token = secrets.token_urlsafe(24)
    server = ChoreoServer(server_loaded, EngineConfig(), ServerConfig(port=0, token=token), Clock())
    await server.start()
    try:
        code, _, body = await http_get(server.port, "/rooms/default/style")
        assert code == 200 and json.loads(body)["style"] == "auto"
        assert (await http_post(server.port, "/rooms/default/style?style=auto"))[0] == 401
        assert (await http_post(server.port, "/rooms/default/style?style=auto", "x" * 24))[0] == 401
        assert (await http_post(server.port, "/rooms/nowhere/style?style=auto", token))[0] == 404
        code, body = await http_post(server.port, "/rooms/default/style?style=bolero", token)
        assert code == 400 and "this library has: auto" in body
        assert (await http_post(server.port, "/rooms/default/style", token))[0] == 400
        assert server.refused["unauthorized"] == 2
        # a web page the operator has open may not change the show, token or not (no --allow-origin: no page may)
        for key, value in (("style", "street"), ("mode", "idle")):
            code, _ = await http_post(server.port, f"/rooms/default/{key}?{key}={value}", token, "https://evil.example")
            assert code == 403, key
        assert server.refused["origin"] == 2
        code, _, body = await http_get(server.port, "/rooms/default/style")
        assert json.loads(body)["style"] == "auto"
        code, _, body = await http_get(server.port, "/rooms/default/mode")
        assert json.loads(body)["mode"] == "auto"
    finally:
        await server.stop()


async def test_a_page_the_origin_policy_lists_may_change_a_room(server_loaded, timeout):
    page = "https://show.example"
    server = ChoreoServer(server_loaded, EngineConfig(), ServerConfig(port=0, allowed_origins=(page,)), Clock())
    await server.start()
    try:
        assert (await http_post(server.port, "/rooms/default/mode?mode=idle", origin=page))[0] == 200
        other = "https://other.example"
        assert (await http_post(server.port, "/rooms/default/mode?mode=dance", origin=other))[0] == 403
        code, _, body = await http_get(server.port, "/rooms/default/mode")
        assert json.loads(body)["mode"] == "idle"
    finally:
        await server.stop()


async def test_a_room_starts_with_its_own_style_and_an_unknown_one_is_refused(server_loaded, timeout):
    """`serve --room-style NAME=STYLE`: add_room(style=...) starts the room with it; others keep the server's."""
    from engine.errors import ConfigError

    first, second = two_styles(server_loaded.index)
    server = ChoreoServer(server_loaded, EngineConfig(style=first), ServerConfig(port=0), Clock(RATE))
    await server.start()
    try:
        room = await asyncio.wait_for(server.add_room("stage-b", ingest=True, style=second), timeout)
        assert room.style_health()["style"] == second
        assert server.default.style_health()["style"] == first
        with pytest.raises(ConfigError, match="unknown style"):
            await asyncio.wait_for(server.add_room("stage-c", ingest=True, style="bolero"), timeout)
        assert "stage-c" not in server.rooms
    finally:
        await server.stop()


def test_room_style_argument() -> None:
    import argparse

    from stream.cli.serve import room_style_arg

    assert room_style_arg("stage-b=street") == ("stage-b", "street")
    assert room_style_arg("default=waltz") == ("default", "waltz")
    for bad in ("stage-b", "stage-b=", "bad name=waltz"):
        with pytest.raises(argparse.ArgumentTypeError):
            room_style_arg(bad)
