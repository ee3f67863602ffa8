"""The server and a relay admit subscribers alike (``stream.net.admission``): one test run against both, on
real sockets: the same status codes, ``Retry-After``, refusal counters in /healthz and /metrics, message limit
and open timeout. The relay's run needs the broker (see test_broker.py); the server's does not."""

from __future__ import annotations

import asyncio
import json
import secrets
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import pytest
from conftest import http_get
from test_broker import broker, fake_engine_and_relay  # noqa: F401 (broker: the fixture the relay's run asks for)
from websockets.asyncio.client import connect
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.http11 import Response

from engine.choreography.choreographer import EngineConfig
from engine.wire import Hello, from_wire
from stream.broker.relay import Relay
from stream.broker.subjects import BrokerAddress
from stream.live.clock import Clock
from stream.net.config import RelayConfig, ServerConfig
from stream.net.server import ChoreoServer

TOKEN = secrets.token_urlsafe(24)
SHOW, EVIL = "https://show.example", "https://evil.example"


@dataclass
class Edge:
    """A running server or relay, as a subscriber and an operator see it."""

    kind: str
    url: Callable[[str], str]
    port: int
    metric_prefix: str  # choreograph_ (the server) or choreograph_relay_
    wait_subscribers: Callable[[int], Awaitable[None]]


@pytest.fixture(params=["server", "relay"])
async def edge(request: pytest.FixtureRequest, timeout: float) -> AsyncIterator[Edge]:
    """The server (no warm-up, small K) or a relay of a fake engine, both with the same subscriber settings:
    one subscriber at most, a subscriber token, one allowed page and a short open timeout."""
    cfg: dict[str, Any] = dict(max_subscribers=1, subscriber_token=TOKEN, allowed_origins=(SHOW,),
                               open_timeout_s=timeout / 2)
    if request.param == "server":
        server = ChoreoServer(request.getfixturevalue("server_loaded"), EngineConfig(k=64),
                              ServerConfig(port=0, warm_up=False, web_root=None, **cfg), Clock(20.0))
        await server.start()
        try:
            yield Edge("server", server.url, server.port, "choreograph_", server.wait_subscribers)
        finally:
            await server.stop()
    else:
        async with fake_engine_and_relay(request.getfixturevalue("broker"), "admission", **cfg) as (_, r):
            yield Edge("relay", r.url, r.port, "choreograph_relay_",
                       lambda n: r.wait_for(lambda rl: rl.n_subscribers >= n))


async def refused(url: str, timeout: float, **kw: Any) -> Response:
    with pytest.raises(InvalidStatus) as exc:
        async with connect(url, compression=None, open_timeout=timeout, **kw):
            pass
    return exc.value.response


@pytest.mark.slow
async def test_the_server_and_a_relay_refuse_subscribers_alike(edge: Edge, timeout: float):
    poses = edge.url("/poses?fps=20")
    good = {"Authorization": f"Bearer {TOKEN}"}
    no_token = await refused(poses, timeout)
    assert no_token.status_code == 401 and no_token.headers["WWW-Authenticate"] == 'Bearer realm="choreograph"'
    assert (await refused(poses, timeout, origin=EVIL, additional_headers=good)).status_code == 403
    assert (await refused(edge.url("/poses?fps=25"), timeout)).status_code == 401  # who first, then the request
    assert (await refused(edge.url("/poses?fps=25"), timeout, additional_headers=good)).status_code == 400
    async with connect(f"{poses}&token={TOKEN}", origin=SHOW, compression=None) as first:
        assert isinstance(from_wire(await asyncio.wait_for(first.recv(), timeout)), Hello)
        await asyncio.wait_for(edge.wait_subscribers(1), timeout)
        busy = await refused(poses, timeout, additional_headers=good)
        assert (busy.status_code, busy.headers.get("Retry-After"), busy.body) == (503, "5", b"too many subscribers\n")
        elsewhere = await refused(edge.url("/poses/nowhere?fps=20"), timeout, additional_headers=good)
        assert (elsewhere.status_code, elsewhere.headers.get("Retry-After")) == (503, "5")  # the limit before the room
        await first.send(b"\x00" * 4097)  # over the subscribers' 4 KiB
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                await asyncio.wait_for(first.recv(), timeout)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
    status, _, body = await http_get(edge.port, "/healthz")
    assert status == 200 and json.loads(body)["refused"] == {"unauthorized": 2, "origin": 1, "busy": 2}
    status, _, text = await http_get(edge.port, "/metrics")
    lines = text.splitlines()
    assert status == 200 and f"# TYPE {edge.metric_prefix}refused_total counter" in lines
    for reason, n in (("unauthorized", 2), ("origin", 1), ("busy", 2)):
        assert f'{edge.metric_prefix}refused_total{{reason="{reason}"}} {n}' in lines
    reader, writer = await asyncio.open_connection("127.0.0.1", edge.port)  # sends nothing: cut at the open timeout
    try:
        assert await asyncio.wait_for(reader.read(), 3 * timeout) == b""
    finally:
        writer.close()


async def test_a_relays_healthz_and_metrics_count_refusals_as_the_servers_do():
    r = Relay(BrokerAddress.parse("nats://127.0.0.1:4222?namespace=unused"),
              RelayConfig(port=0, web_root=None, max_subscribers=1))  # never started: no broker needed
    assert r.health()["refused"] == {"unauthorized": 0, "origin": 0, "busy": 0}
    full = r.admission.subscriber(Headers(), "fps=20", r.state, True, r.cfg.max_subscribers)
    assert full is not None and full.headers["Retry-After"] == "5"
    assert r.health()["refused"] == r.admission.refused == {"unauthorized": 0, "origin": 0, "busy": 1}
    assert 'choreograph_relay_refused_total{reason="busy"} 1' in r.metrics_text().splitlines()
