"""Who may connect: loopback by default, publisher and subscriber tokens, the Origin policy, no traversal,
no token in any log line."""

from __future__ import annotations

import asyncio
import logging
import secrets

import pytest
from conftest import http_get
from test_server import RATE, running
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from engine.errors import ConfigError
from engine.wire import Hello, Status, from_wire
from stream.cli.main import main
from stream.live.clock import Clock
from stream.net.config import ServerConfig
from stream.net.publisher import WebSocketSink
from stream.net.security import OriginPolicy, is_loopback, redact

TOKEN = secrets.token_urlsafe(24)
SUB_TOKEN = secrets.token_urlsafe(24)


def test_loopback_is_the_default_and_beyond_it_a_token_is_required():
    assert ServerConfig().host == "127.0.0.1"
    for host in ("127.0.0.1", "::1", "localhost", "127.0.0.2"):
        assert is_loopback(host)
        ServerConfig(host=host)
    for host in ("0.0.0.0", "::", "", "192.168.1.10", "stage.example"):
        assert not is_loopback(host)
        with pytest.raises(ConfigError, match="--token"):
            ServerConfig(host=host)
        ServerConfig(host=host, token=TOKEN)
    with pytest.raises(ConfigError, match="at least 16"):
        ServerConfig(token="short")
    with pytest.raises(ConfigError, match="at least 16"):
        ServerConfig(subscriber_token="has a space in it, quite long")


def test_serve_beyond_loopback_without_a_token_fails_before_loading_anything(capsys, monkeypatch):
    monkeypatch.delenv("CHOREOGRAPH_TOKEN", raising=False)
    rc = main(["serve", "--host", "0.0.0.0", "--port", "0", "--replay", "nonexistent.wav"])
    err = capsys.readouterr().err
    assert rc == 2 and "--token" in err and "CHOREOGRAPH_TOKEN" in err


def test_origin_policy():
    default = OriginPolicy()
    assert default.allows(None, publishing=True) and default.allows(None, publishing=False)
    assert default.allows("https://evil.example", publishing=False)  # anyone may watch
    assert not default.allows("https://evil.example", publishing=True)  # no page may publish
    listed = OriginPolicy(("https://show.example",))
    assert listed.allows("https://show.example/", publishing=True) and listed.allows("HTTPS://SHOW.EXAMPLE", False)
    assert not listed.allows("https://evil.example", publishing=False)
    assert listed.allows(None, publishing=False)  # not a browser page: tokens decide


def test_redaction():
    assert TOKEN not in redact(f"< GET /ingest?fps=20&token={TOKEN} HTTP/1.1")
    assert TOKEN not in redact(f"< Authorization: Bearer {TOKEN}")
    assert redact("GET /poses?fps=20") == "GET /poses?fps=20"


async def _status_of(url: str, **kw) -> int:
    with pytest.raises(InvalidStatus) as refused:
        async with connect(url, compression=None, **kw):
            pass
    return refused.value.response.status_code


async def test_tokens_origins_and_nothing_secret_in_the_logs(server_loaded, server_song, caplog, timeout):
    caplog.set_level(logging.DEBUG)
    async with running(server_loaded, Clock(RATE), ingest=True, warm_up=False, token=TOKEN,
                       subscriber_token=SUB_TOKEN) as server:
        ingest, poses = server.url("/ingest"), server.url("/poses?fps=20")
        # publishers: no token, a wrong one, a subscriber's token: 401
        assert await _status_of(ingest) == 401
        assert await _status_of(ingest, additional_headers={"Authorization": "Bearer " + "x" * 32}) == 401
        assert await _status_of(ingest, additional_headers={"Authorization": f"Bearer {SUB_TOKEN}"}) == 401
        with pytest.raises(Exception, match="HTTP 401.*--token"):
            await WebSocketSink(ingest).begin("test", 24_000, 1)
        # a browser page may not publish, even with the token
        assert await _status_of(ingest, additional_headers={"Authorization": f"Bearer {TOKEN}",
                                                            "Origin": "https://evil.example"}) == 403
        # subscribers need their token (header or query)
        assert await _status_of(poses) == 401
        assert await _status_of(f"{poses}&token={TOKEN}") == 401
        async with connect(f"{poses}&token={SUB_TOKEN}", compression=None) as ws:
            assert isinstance(from_wire(await asyncio.wait_for(ws.recv(), timeout)), Hello)
        # the right publisher token streams (header; and the query form for clients that cannot set headers)
        client = asyncio.create_task(_first_status(f"{poses}&token={SUB_TOKEN}", timeout))
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        sink = WebSocketSink(ingest, token=TOKEN)
        sid = await sink.begin("test", 24_000, 1)
        await sink.feed(server_song[:24_000])
        await sink.end()
        assert sid == 1 and (await client).state == "started"
        async with connect(f"{ingest}?token={TOKEN}", compression=None) as ws:
            assert ws.response is not None and ws.response.status_code == 101
        assert server.health()["refused"]["unauthorized"] >= 6 and server.health()["refused"]["origin"] == 1
    text = "\n".join(r.getMessage() for r in caplog.records) + caplog.text
    assert "GET /ingest" in text  # the request lines were logged (at debug) ...
    assert TOKEN not in text and SUB_TOKEN not in text  # ... without the tokens


async def _first_status(url: str, timeout: float) -> Status:
    async with connect(url, compression=None) as ws:
        while True:
            msg = from_wire(await asyncio.wait_for(ws.recv(), timeout))
            if isinstance(msg, Status):
                return msg


async def test_origin_allow_list_on_a_running_server(server_loaded, timeout):
    async with running(server_loaded, Clock(RATE), warm_up=False,
                       allowed_origins=("https://show.example",)) as server:
        url = server.url("/poses?fps=20")
        assert await _status_of(url, origin="https://evil.example") == 403
        for kw in ({"origin": "https://show.example"}, {}):
            async with connect(url, compression=None, **kw) as ws:
                assert isinstance(from_wire(await asyncio.wait_for(ws.recv(), timeout)), Hello)


TRAVERSALS = ("/../../etc/passwd", "/%2e%2e/%2e%2e/etc/passwd", "/assets/..%2f..%2f..%2fserver.py",
              "/audio/../../etc/passwd", "/audio/..%2f..%2fetc%2fpasswd", "/..\\..\\etc\\passwd",
              "/%00index.html", "/.git/config", "//etc/passwd", "/poses/../../etc/passwd")


async def test_no_path_leaves_the_web_root(server_loaded, tmp_path, timeout):
    root = tmp_path / "dist"
    root.mkdir()
    (root / "index.html").write_text("<p>viewer</p>")
    (tmp_path / "secret.txt").write_text("root:x:0:0")
    async with running(server_loaded, Clock(RATE), warm_up=False, web_root=root) as server:
        for path in TRAVERSALS + ("/../secret.txt", "/%2e%2e/secret.txt"):
            code, _, body = await asyncio.wait_for(http_get(server.port, path), timeout)
            assert code in (400, 404), path
            assert "root:" not in body, path
        code, _, body = await asyncio.wait_for(http_get(server.port, "/"), timeout)
        assert code == 200 and "viewer" in body
