"""Who may connect: loopback checks, bearer tokens, the browser Origin allow-list and token redaction in logs."""

from __future__ import annotations

import hmac
import ipaddress
import logging
import re
from dataclasses import dataclass
from http import HTTPStatus
from urllib.parse import parse_qs

from websockets.datastructures import Headers
from websockets.http11 import Response

from engine.errors import ConfigError

from .web import text_response

TOKEN_ENV = "CHOREOGRAPH_TOKEN"
"""Environment variable read when ``--token`` is not given (keeps the token out of process listings)."""

SUBSCRIBER_TOKEN_ENV = "CHOREOGRAPH_SUBSCRIBER_TOKEN"

MIN_TOKEN_CHARS = 16

_TOKEN_IN_TEXT = re.compile(r"((?:^|[?&\s])token=)[^&\s\"']*|(Bearer\s+)\S+", re.IGNORECASE)


def is_loopback(host: str) -> bool:
    """True for addresses only this machine can reach (127.0.0.0/8, ::1, 'localhost')."""
    h = host.strip().strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False  # a host name, '' or '0.0.0.0'-like wildcard: assume reachable from outside


def check_token(token: str | None, what: str) -> str | None:
    """``token`` if usable (None stays None), else ConfigError: tokens are long enough to resist guessing."""
    if token is None:
        return None
    if len(token) < MIN_TOKEN_CHARS or any(c.isspace() for c in token) or "&" in token:
        raise ConfigError(f"{what} must be at least {MIN_TOKEN_CHARS} characters without spaces or '&' "
                          f"(e.g. python -c 'import secrets; print(secrets.token_urlsafe(24))')")
    return token


def presented_token(headers: Headers, query: str) -> str | None:
    """The token a client presented: ``Authorization: Bearer T`` or, for browsers (which cannot set
    headers on a WebSocket), ``?token=T``."""
    auth = headers.get("Authorization")
    if auth is not None:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    vals = parse_qs(query).get("token")
    return vals[-1] if vals else None


def token_ok(expected: str | None, headers: Headers, query: str) -> bool:
    """No token required, or the presented one matches (constant-time comparison)."""
    if expected is None:
        return True
    got = presented_token(headers, query)
    return got is not None and hmac.compare_digest(got.encode(), expected.encode())


@dataclass(frozen=True)
class OriginPolicy:
    """Which browser pages may open WebSockets here. A request without an Origin header is not from a
    browser page and is not judged here (tokens guard those). ``allowed`` None: any page may subscribe,
    but no page may publish audio (a web page must not feed a show's engine behind its owner's back)."""

    allowed: tuple[str, ...] | None = None

    def allows(self, origin: str | None, publishing: bool) -> bool:
        if origin is None:
            return True
        if self.allowed is None:
            return not publishing
        return origin.rstrip("/").lower() in {o.rstrip("/").lower() for o in self.allowed}


def unauthorized() -> Response:
    """HTTP 401 for a request without the token it needs, saying how to present one."""
    return text_response(HTTPStatus.UNAUTHORIZED, "a valid token is needed (Authorization: Bearer T)\n",
                         extra=[("WWW-Authenticate", 'Bearer realm="choreograph"')])


def refusal(origins: OriginPolicy, expected_token: str | None, headers: Headers, query: str,
            publishing: bool) -> tuple[str, Response] | None:
    """Why a WebSocket request may not connect, and the HTTP answer: ("origin", 403) for a browser page the
    policy refuses, ("unauthorized", 401) without the token; None: it may. ``admission.Admission`` asks it
    for the server and relays alike."""
    if not origins.allows(headers.get("Origin"), publishing):
        return "origin", text_response(HTTPStatus.FORBIDDEN, "this page's origin may not connect here\n")
    if not token_ok(expected_token, headers, query):
        return "unauthorized", unauthorized()
    return None


class RedactTokens(logging.Filter):
    """Replaces token values (``token=...``, ``Bearer ...``) in log records with '***'."""

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        red = redact(msg)
        if red != msg:
            record.msg, record.args = red, None
        return True


def redact(text: str) -> str:
    """``text`` with every token value replaced by '***'."""
    return _TOKEN_IN_TEXT.sub(lambda m: (m.group(1) or m.group(2)) + "***", text)


_FILTER = RedactTokens()


def install_redaction(names: tuple[str, ...] = ("websockets.server", "websockets.client")) -> None:
    """Attach the redaction filter to the loggers that write request lines and headers (websockets' own, at
    debug level), and to the root logger's handlers for everything else (idempotent)."""
    for name in names:
        lg = logging.getLogger(name)
        if _FILTER not in lg.filters:
            lg.addFilter(_FILTER)
    for h in logging.getLogger().handlers:
        if _FILTER not in h.filters:
            h.addFilter(_FILTER)
