"""One admission for the server and relays: the checks in one order, 503 with Retry-After, refusals counted."""

from __future__ import annotations

import logging
import secrets
from types import SimpleNamespace
from typing import Any

import pytest
from websockets.datastructures import Headers
from websockets.http11 import Response

from engine.errors import ConfigError
from stream.net.admission import BUSY_RETRY_AFTER_S, REFUSAL_REASONS, Admission, fps_refusal
from stream.net.config import ServerConfig, SubscriberConfig
from stream.net.prometheus import refused_lines
from stream.net.starting import LISTEN_BACKLOG

TOKEN = secrets.token_urlsafe(24)
PUB_TOKEN = secrets.token_urlsafe(24)
SHOW, EVIL = "https://show.example", "https://evil.example"
GOOD = {"Authorization": f"Bearer {TOKEN}"}


def edge(max_subscribers: int = 2) -> Admission:
    cfg = SubscriberConfig(max_subscribers=max_subscribers, subscriber_token=TOKEN, allowed_origins=(SHOW,),
                           web_root=None)
    return Admission(cfg, "relay")


def code(r: Response | None) -> int | None:
    return None if r is None else r.status_code


def test_a_subscriber_passes_origin_token_state_and_the_limit():
    a = edge()
    ok = dict(query="fps=20", state="running", ready=True, subscribers=1)
    assert a.subscriber(Headers(GOOD), **ok) is None
    assert a.subscriber(Headers(Origin=SHOW), **{**ok, "query": f"fps=20&token={TOKEN}"}) is None  # browsers
    no_token = a.subscriber(Headers(), **ok)
    assert code(no_token) == 401 and no_token is not None
    assert no_token.headers["WWW-Authenticate"] == 'Bearer realm="choreograph"'
    assert code(a.subscriber(Headers(Authorization="Bearer " + "x" * 24), **ok)) == 401
    assert code(a.subscriber(Headers({**GOOD, "Origin": EVIL}), **ok)) == 403
    stopping = a.subscriber(Headers(GOOD), **{**ok, "state": "stopping", "ready": False})
    assert code(stopping) == 503 and stopping is not None and stopping.body == b"relay is stopping\n"
    assert "Retry-After" not in stopping.headers
    full = a.subscriber(Headers(GOOD), **{**ok, "subscribers": 2})
    assert code(full) == 503 and full is not None and full.body == b"too many subscribers\n"
    assert full.headers["Retry-After"] == str(BUSY_RETRY_AFTER_S) == "5"
    assert a.refused == {"unauthorized": 2, "origin": 1, "busy": 1}  # a refused state is not a refusal of the client
    assert tuple(a.refused) == REFUSAL_REASONS


def test_the_checks_come_in_one_order():
    a = edge(max_subscribers=1)
    worst: dict[str, Any] = dict(query="fps=25", state="stopping", ready=False, subscribers=9)
    assert code(a.subscriber(Headers({**GOOD, "Origin": EVIL}), **worst)) == 403  # the origin first
    assert code(a.subscriber(Headers(), **worst)) == 401  # then the token
    assert a.subscriber(Headers(GOOD), **worst).body == b"relay is stopping\n"  # type: ignore[union-attr]
    assert code(a.subscriber(Headers(GOOD), **{**worst, "ready": True})) == 503  # then the limit
    assert a.subscriber(Headers(GOOD), **{**worst, "ready": True, "subscribers": 0}) is None  # fps: the edge's
    assert a.refused == {"unauthorized": 1, "origin": 1, "busy": 1}


def test_without_a_token_or_a_list_anyone_may_watch_up_to_the_limit():
    a = Admission(SubscriberConfig(max_subscribers=1, web_root=None), "server")
    assert a.subscriber(Headers(Origin=EVIL), "", "waiting", True, 0) is None  # any page may watch
    assert code(a.subscriber(Headers(), "", "waiting", True, 1)) == 503
    assert a.refused == {"unauthorized": 0, "origin": 0, "busy": 1}


def test_publishers_need_their_token_and_only_they_may_send_big_messages(caplog):
    caplog.set_level(logging.WARNING)
    cfg = ServerConfig(token=PUB_TOKEN, subscriber_token=TOKEN, web_root=None)
    a = Admission(cfg, "server", cfg.token, cfg.max_ingest_message)
    conn: Any = SimpleNamespace(protocol=SimpleNamespace(max_message_size=cfg.max_subscriber_message))
    for headers in (Headers(), Headers(GOOD), Headers({"Authorization": f"Bearer {PUB_TOKEN}", "Origin": SHOW})):
        assert code(a.publisher(conn, headers, "", "waiting", True)) in (401, 403)  # no page may publish by default
        assert conn.protocol.max_message_size == cfg.max_subscriber_message
    assert code(a.publisher(conn, Headers(), f"token={PUB_TOKEN}", "stopping", False)) == 503
    assert conn.protocol.max_message_size == cfg.max_subscriber_message
    assert a.publisher(conn, Headers({"Authorization": f"Bearer {PUB_TOKEN}"}), "", "waiting", True) is None
    assert conn.protocol.max_message_size == cfg.max_ingest_message == 2 ** 20
    assert code(a.authorize(Headers(GOOD), "style=x", "a style change for room default")) == 401
    # a room's setting is changed as a publisher publishes: a page the policy does not list may not, token or not
    assert code(a.authorize(Headers(Origin=EVIL), f"token={PUB_TOKEN}", "a style change")) == 403
    assert a.authorize(Headers(), f"token={PUB_TOKEN}", "a style change") is None  # not a browser page
    assert a.refused == {"unauthorized": 3, "origin": 2, "busy": 0}
    text = caplog.text
    assert "refused a publisher: origin" in text and "refused a style change for room default: unauthorized" in text
    assert PUB_TOKEN not in text and TOKEN not in text
    with pytest.raises(ConfigError, match="no publishers"):
        edge().publisher(conn, Headers(), "", "running", True)


def test_the_listener_options_carry_the_open_timeout_and_the_subscribers_message_limit():
    cfg = SubscriberConfig(open_timeout_s=3.5, max_subscriber_message=1234, write_limit=999, close_timeout_s=1.5,
                           web_root=None)
    assert Admission(cfg, "relay").serve_options() == {
        "compression": None, "write_limit": 999, "close_timeout": 1.5, "open_timeout": 3.5, "max_size": 1234,
        "backlog": LISTEN_BACKLOG}


def test_fps_and_the_refusal_counter_text():
    assert fps_refusal("") is None and fps_refusal("fps=60") is None
    for q in ("fps=25", "fps=abc", "fps=20&fps=0"):
        r = fps_refusal(q)
        assert code(r) == 400 and r is not None and r.body == b"fps must be one of 20, 30, 60\n"
    assert refused_lines("choreograph_relay_refused_total", {"unauthorized": 1, "origin": 0, "busy": 2}) == [
        "# HELP choreograph_relay_refused_total Connections refused, by reason.",
        "# TYPE choreograph_relay_refused_total counter",
        'choreograph_relay_refused_total{reason="unauthorized"} 1',
        'choreograph_relay_refused_total{reason="origin"} 0',
        'choreograph_relay_refused_total{reason="busy"} 2']
