"""Room names: what they may be and the default room's name (light: no engine imports, for the relay)."""

from __future__ import annotations

import re

from engine.errors import ConfigError

DEFAULT_ROOM = "default"
"""The room of the un-named paths (/poses, /ingest)."""

ROOM_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
"""Room names: letters, digits, '-' and '_', 1 to 64 characters (safe in URLs and broker subjects)."""


def check_room_name(name: str) -> str:
    """``name`` if it is a valid room name, else ConfigError saying what is allowed."""
    if not ROOM_NAME.match(name):
        raise ConfigError(f"bad room name {name!r}: use 1-64 letters, digits, '-' or '_'")
    return name
