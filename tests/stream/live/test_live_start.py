"""A fast, talkative start and a stream without stalls: the early listener, the engine's lead, idle pacers."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
from conftest import http_get
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from engine.choreography.choreographer import EngineConfig
from engine.choreography.dance import n_output_frames
from engine.choreography.hops import Hop, HopScheduler, engine_first_hop
from engine.choreography.live import LiveDancer
from engine.wire import Hello, Pose, Status, from_wire
from stream.live.clock import Clock
from stream.live.sources import ReplaySource
from stream.net.config import ServerConfig
from stream.net.server import ChoreoServer
from stream.net.starting import EarlyListener, bind_socket

pytestmark = pytest.mark.slow


async def test_the_port_answers_starting_until_the_server_takes_over_the_same_socket(server_loaded, timeout):
    early = EarlyListener(bind_socket("127.0.0.1", 0))
    await early.start()
    port = early.port
    early.set_phase("building the clip-index cache", "256/2268 clips", 256 / 2268)
    code, _, body = await asyncio.wait_for(http_get(port, "/healthz"), timeout)
    h = json.loads(body)
    assert code == 200 and h["state"] == "starting" and h["phase"] == "building the clip-index cache"
    assert h["progress"] == round(256 / 2268, 3) and h["detail"] == "256/2268 clips"
    with pytest.raises(InvalidStatus) as refused:  # no subscriber before the server is ready
        await asyncio.wait_for(connect(f"ws://127.0.0.1:{port}/poses", compression=None), timeout)
    assert refused.value.response.status_code == 503
    server = ChoreoServer(server_loaded, EngineConfig(), ServerConfig(port=0, warm_up=False))
    await server.start(early)
    try:
        assert server.port == port  # the same socket: the port never closed
        code, _, body = await asyncio.wait_for(http_get(port, "/healthz"), timeout)
        assert code == 200 and json.loads(body)["state"] == "waiting"
        async with connect(server.url("/poses"), compression=None) as ws:
            assert isinstance(from_wire(await asyncio.wait_for(ws.recv(), timeout)), Hello)
        assert early.answered == 2  # the two requests before the take-over, none after
    finally:
        await server.stop()


def test_the_engine_chooses_each_node_lead_seconds_before_it_is_due(server_loaded, server_song):
    """At latency 0 with a 0.3-s lead the hops end at k + 0.7 s and the node for second k + 1 comes out of
    the hop that ends then; with no lead, it comes out of the hop that ends at k + 1 (when it is due)."""
    rates = server_loaded.library.rates
    audio = server_song[: 6 * rates.sample_rate]
    for lead in (0.3, 0.0):
        d = LiveDancer(server_loaded.choreographer(EngineConfig(k=64)), 0.0, rates, lead_s=lead)
        assert [n.t for n in d.begin().nodes] == [0]
        sched = HopScheduler(rates, engine_first_hop(0.0, lead, rates))
        for hop in sched.feed(audio):
            got = [n.t for n in d.hop(hop).nodes]
            end = hop.end / rates.sample_rate
            assert end == pytest.approx(hop.index + 1 - lead)
            assert got == [hop.index + 1]  # due at music time index + 1, chosen at index + 1 - lead
    with pytest.raises(ValueError):
        LiveDancer(server_loaded.choreographer(EngineConfig(k=64)), 0.0, rates, lead_s=1.0)


def test_hops_with_a_short_first_hop_do_not_depend_on_block_sizes():
    rng = np.random.default_rng(3)
    x = rng.standard_normal(3 * 24_000 + 123).astype(np.float32)
    first = engine_first_hop(5.0, 0.3)
    assert first == 16_800
    whole = HopScheduler(first=first).feed(x)
    s = HopScheduler(first=first)
    parts: list[Hop] = []
    for a, b in zip([0, 7, 16_799, 16_800, 50_000], [7, 16_799, 16_800, 50_000, x.shape[0]], strict=True):
        parts += s.feed(x[a:b])
    assert [(h.start, h.n) for h in parts] == [(h.start, h.n) for h in whole] == [
        (0, 16_800), (16_800, 24_000), (40_800, 24_000)]
    assert s.finish().n == whole_rest(x.shape[0], first)
    assert all(np.array_equal(a.samples, b.samples) for a, b in zip(parts, whole, strict=True))
    assert engine_first_hop(0.0, 0.0) == 24_000 and engine_first_hop(5.0, 0.0) == 24_000


def whole_rest(n: int, first: int) -> int:
    return (n - first) % 24_000


async def test_a_pacer_without_subscribers_sleeps_and_a_late_viewer_gets_the_frames_it_would_have(
        server_loaded, server_song, timeout):
    """Nobody watches while the song starts: the pacers sleep. A viewer who comes later gets consecutive
    frames from where a counting pacer would be, with ``seq`` as if every frame had been counted
    (one stream from server start: seq == frame)."""
    clock = Clock(8.0)
    server = ChoreoServer(server_loaded, EngineConfig(), ServerConfig(port=0, warm_up=False, queue_frames=4096),
                          clock)
    await server.start()
    try:
        server.play(ReplaySource(server_song, clock))
        await asyncio.wait_for(_until_node(server, 3), timeout)  # the song is 3 s in, unwatched
        frames: list[Pose] = []
        async with connect(server.url("/poses?fps=30"), compression=None) as ws:
            async with asyncio.timeout(3 * timeout):
                async for data in ws:
                    msg = from_wire(data)
                    if isinstance(msg, Pose):
                        frames.append(msg)
                    elif isinstance(msg, Status) and msg.state == "ended":
                        break
    finally:
        await server.stop()
    assert frames[0].frame >= 2 * 30  # joined late
    assert [f.frame for f in frames] == list(range(frames[0].frame, frames[0].frame + len(frames)))
    assert all(f.seq == f.frame for f in frames)
    assert frames[-1].frame == n_output_frames(server_song.shape[0] / server_loaded.library.rates.sample_rate, 30) - 1


async def _until_node(server: ChoreoServer, t: int) -> None:
    """Wait until the default room's stream has its node for second t (woken by the timeline's changes)."""
    p = server.default.pipeline
    while p.playing is None:
        await asyncio.sleep(0.01)  # the engine task takes the stream's start from its queue
    s = p.playing
    while t not in s.timeline.nodes:
        await s.changed().wait()


def test_the_event_loop_is_asyncios_when_asked_or_without_uvloop(monkeypatch):
    from stream.net.starting import run_event_loop

    async def which() -> str:
        return type(asyncio.get_running_loop()).__module__

    monkeypatch.setenv("CHOREOGRAPH_EVENT_LOOP", "asyncio")
    assert run_event_loop(which()).startswith("asyncio")
    monkeypatch.setenv("CHOREOGRAPH_EVENT_LOOP", "auto")
    try:
        import uvloop  # noqa: F401
    except ImportError:
        assert run_event_loop(which()).startswith("asyncio")
    else:
        assert run_event_loop(which()).startswith("uvloop")
