"""Admission at an edge (the server, a relay): every check a WebSocket client passes, and its refusals counted."""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

from websockets.asyncio.server import ServerConnection
from websockets.datastructures import Headers
from websockets.http11 import Response

from engine.errors import ConfigError
from engine.wire import POSE_FPS

from .config import SubscriberConfig
from .fanout import query_fps
from .security import OriginPolicy, refusal
from .starting import LISTEN_BACKLOG
from .web import text_response

log = logging.getLogger(__name__)

REFUSAL_REASONS = ("unauthorized", "origin", "busy")
"""The refusals an edge counts (``refused`` in /healthz, ``..._refused_total{reason}`` in /metrics)."""

BUSY_RETRY_AFTER_S = 5
"""The ``Retry-After`` (seconds) of the 503 a subscriber beyond ``max_subscribers`` gets."""


def fps_refusal(query: str) -> Response | None:
    """HTTP 400 when a /poses query asks for a frame rate that is not one of POSE_FPS; None when it is fine."""
    if query_fps(query) is None:
        return text_response(HTTPStatus.BAD_REQUEST, f"fps must be one of {', '.join(map(str, POSE_FPS))}\n")
    return None


class Admission:
    """Who may connect to an edge and how many, the same on the server and on every relay.

    A subscriber (/poses) passes, in this order: the browser Origin policy and the subscriber token
    (``security.refusal``: 403, 401), the edge's state (503 while it is not ready), ``max_subscribers``
    (503 with ``Retry-After``); the edge then checks the path it asked for (room, fps). A publisher (the
    server's /ingest) passes the Origin policy and the publisher token, then the state. ``serve_options``
    gives the listener's open timeout and message size limits. Refusals are counted by reason
    (``refused``, REFUSAL_REASONS) for /healthz and /metrics.

    ``edge`` names the edge in its answers ("server is stopping"); ``publisher_token`` and
    ``max_publisher_message``: the server's publishers (a relay takes none)."""

    def __init__(self, cfg: SubscriberConfig, edge: str, publisher_token: str | None = None,
                 max_publisher_message: int | None = None) -> None:
        self.cfg = cfg
        self.edge = edge
        self.origins = OriginPolicy(cfg.allowed_origins)
        self.publisher_token = publisher_token
        self.max_publisher_message = max_publisher_message
        self.refused: dict[str, int] = dict.fromkeys(REFUSAL_REASONS, 0)

    def serve_options(self) -> dict[str, Any]:
        """The keywords for websockets' ``serve``: no compression, the write limit, the close timeout, the open
        timeout (the whole handshake must arrive within it: slow clients are cut) and, default-deny, the
        subscribers' small message limit from the first byte (``publisher`` raises it for a publisher; frames
        pipelined with a request are held to it); the shared listen backlog."""
        cfg = self.cfg
        return {"compression": None, "write_limit": cfg.write_limit, "close_timeout": cfg.close_timeout_s,
                "open_timeout": cfg.open_timeout_s, "max_size": cfg.max_subscriber_message,
                "backlog": LISTEN_BACKLOG}

    def subscriber(self, headers: Headers, query: str, state: str, ready: bool, subscribers: int) -> Response | None:
        """The answer refusing a /poses handshake, or None: it may connect. ``state``: the edge's (named in
        the 503 when not ``ready``); ``subscribers``: how many it serves now."""
        refused = self._client(headers, query, False, state, ready)
        if refused is not None:
            return refused
        if subscribers >= self.cfg.max_subscribers:
            self.refused["busy"] += 1
            log.debug("refused a subscriber: busy (%d subscribers)", subscribers)
            return text_response(HTTPStatus.SERVICE_UNAVAILABLE, "too many subscribers\n",
                                 extra=[("Retry-After", str(BUSY_RETRY_AFTER_S))])
        return None

    def publisher(self, connection: ServerConnection, headers: Headers, query: str, state: str,
                  ready: bool) -> Response | None:
        """The answer refusing a publisher's handshake, or None; once it passes, ``connection`` may send
        messages up to ``max_publisher_message``. ConfigError on an edge that takes no publishers."""
        if self.max_publisher_message is None:
            raise ConfigError(f"this {self.edge} takes no publishers")
        refused = self._client(headers, query, True, state, ready)
        if refused is None:
            connection.protocol.max_message_size = self.max_publisher_message
        return refused

    def authorize(self, headers: Headers, query: str, what: str) -> Response | None:
        """An HTTP request that changes a room (``what`` it would do, for the log), judged as a publisher is: HTTP
        403 for a browser page the Origin policy does not let publish (a page the operator has open must not
        change the show: without ``--allow-origin`` no page may), 401 without the publisher token, each counted;
        None: it may (no Origin header and the token, or no token set)."""
        refused = refusal(self.origins, self.publisher_token, headers, query, True)
        if refused is not None:
            self._count(refused[0], what)
            return refused[1]
        return None

    def _client(self, headers: Headers, query: str, publishing: bool, state: str, ready: bool) -> Response | None:
        refused = refusal(self.origins, self.publisher_token if publishing else self.cfg.subscriber_token,
                          headers, query, publishing)
        if refused is not None:
            self._count(refused[0], "a publisher" if publishing else "a subscriber")
            return refused[1]
        if not ready:
            return text_response(HTTPStatus.SERVICE_UNAVAILABLE, f"{self.edge} is {state}\n")
        return None

    def _count(self, reason: str, what: str) -> None:
        self.refused[reason] += 1
        log.warning("refused %s: %s", what, reason)
