"""The URL grammar of the server and the relay: room names, the room paths and the addresses they print.

``/poses``, ``/ingest`` and ``/audio`` name the default room; ``/poses/NAME`` (and so on) the room NAME.
Light (no engine imports), so the relay and the command line use it too."""

from __future__ import annotations

import re

from engine.errors import ConfigError

DEFAULT_ROOM = "default"
"""The room of the un-named paths (/poses, /ingest, /audio)."""

ROOM_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
"""Room names: letters, digits, '-' and '_', 1 to 64 characters (safe in URLs and broker subjects)."""

AUDIO_PATH = "/audio"
"""Where a room's replayed file is served (``/audio/NAME`` for a room other than the default)."""

WEBSOCKET_HEADS = ("poses", "ingest")
"""The first path segments that open WebSockets (everything else is plain HTTP)."""


def check_room_name(name: str) -> str:
    """``name`` if it is a valid room name, else ConfigError saying what is allowed."""
    if not ROOM_NAME.match(name):
        raise ConfigError(f"bad room name {name!r}: use 1-64 letters, digits, '-' or '_'")
    return name


def room_path(path: str) -> tuple[str, str | None]:
    """(head, room) of a request's path: ``head`` is its first segment (``poses``, ``ingest``, ``audio``, ...);
    ``room`` is DEFAULT_ROOM for ``/HEAD``, NAME for ``/HEAD/NAME`` (not checked: see ``check_room_name``)
    and None for any deeper path."""
    parts = path.split("/")
    head = parts[1] if len(parts) > 1 else ""
    return head, parts[2] if len(parts) == 3 else (DEFAULT_ROOM if len(parts) == 2 else None)


def audio_path(room: str) -> str:
    """Where room ``room``'s replayed file is served: /audio for the default room, /audio/NAME for others."""
    return AUDIO_PATH if room == DEFAULT_ROOM else f"{AUDIO_PATH}/{room}"


def address(host: str, port: int, path: str) -> str:
    """The URL a client uses for ``path`` on ``host``:``port``: ws:// for WebSocket paths, else http://
    (an IPv6 host in brackets)."""
    where = host if ":" not in host else f"[{host}]"
    scheme = "ws" if room_path(path.split("?")[0])[0] in WEBSOCKET_HEADS else "http"
    return f"{scheme}://{where}:{port}{path}"
