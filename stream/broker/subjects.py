"""What travels through the broker: addresses, subject and key names, hello records, and reading a message's
type and send time from its bytes without decoding it (shared by engines and relays)."""

from __future__ import annotations

import re
import secrets
import struct
import time
from dataclasses import dataclass
from urllib.parse import parse_qs

import msgpack

from engine.errors import ConfigError
from engine.wire import WireError, from_wire

from ..net.urls import check_room_name

DEFAULT_BROKER = "nats://127.0.0.1:4222"
DEFAULT_NAMESPACE = "choreo"
_NAMESPACE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")
_SENT = b"\xa4sent\xcb"  # msgpack: the key "sent", then a float64
_DOUBLE = struct.Struct(">d")


@dataclass(frozen=True)
class BrokerAddress:
    """Broker servers, the namespace that prefixes every subject and bucket, and (engine side) a room rename.

    Written ``nats://HOST:PORT[,nats://HOST2:PORT][?namespace=NS][&room=NAME]``; ``room`` publishes a
    one-room server's default room under NAME (one engine process per room)."""

    servers: tuple[str, ...]
    namespace: str = DEFAULT_NAMESPACE
    room: str | None = None

    @classmethod
    def parse(cls, url: str, namespace: str | None = None) -> BrokerAddress:
        base, _, query = url.strip().partition("?")
        q = parse_qs(query)
        ns = namespace or q.get("namespace", [DEFAULT_NAMESPACE])[-1]
        if not _NAMESPACE.match(ns):
            raise ConfigError(f"bad broker namespace {ns!r}: use 1-32 letters, digits, '-' or '_'")
        room = q.get("room", [None])[-1]
        servers = []
        for s in base.split(","):
            s = s.strip()
            if not s:
                continue
            if "://" not in s:
                s = f"nats://{s}"
            if s.split("://", 1)[0] not in ("nats", "tls", "ws", "wss"):
                raise ConfigError(f"not a NATS address: {s} (use nats://HOST:PORT)")
            servers.append(s)
        if not servers:
            raise ConfigError(f"no broker address in {url!r} (use nats://HOST:PORT)")
        return cls(tuple(servers), ns, check_room_name(room) if room else None)

    @property
    def display(self) -> str:
        return f"{','.join(self.servers)} (namespace {self.namespace})"


# ---------------------------------------------------------------------------------------------- subjects
def frames_subject(ns: str, room: str, fps: int, instance: str) -> str:
    """Where an engine instance publishes one room's messages at one fps: poses, statuses and its hellos."""
    return f"{ns}.room.{room}.{fps}.{instance}"


def frames_filter(ns: str, room: str, fps: int) -> str:
    """What a relay subscribes to for a room at one fps (any engine instance)."""
    return f"{ns}.room.{room}.{fps}.*"


def hello_bucket(ns: str) -> str:
    return f"{ns}-hello"


def hello_key(room: str, fps: int) -> str:
    return f"{room}.{fps}"


def new_instance() -> str:
    """An engine instance's id: its start time (ms, hex, fixed width: a later start sorts later), 32 random bits."""
    return f"{time.time_ns() // 1_000_000:012x}{secrets.token_hex(4)}"


_INSTANCE = re.compile(r"^[0-9a-f]{20}$")


def is_instance(text: str) -> bool:
    """``text`` has the form of ``new_instance``'s ids (anything else on a frames subject is not an engine's)."""
    return bool(_INSTANCE.match(text))


@dataclass(frozen=True)
class HelloRecord:
    """A KV value: the encoded hello a viewer gets first, and the engine instance that made it."""

    instance: str
    hello: bytes
    at: float = 0.0

    def pack(self) -> bytes:
        return msgpack.packb({"instance": self.instance, "hello": self.hello, "at": self.at}, use_bin_type=True)

    @classmethod
    def unpack(cls, data: bytes) -> HelloRecord:
        try:
            d = msgpack.unpackb(data, raw=False)
            if not isinstance(d, dict) or not isinstance(d.get("hello"), bytes):
                raise TypeError("not a map with the hello's bytes")
            rec = cls(str(d["instance"]), d["hello"], float(d.get("at", 0.0)))
        except (ValueError, KeyError, TypeError, msgpack.ExtraData, msgpack.FormatError) as exc:
            raise WireError(f"bad hello record in the broker's KV bucket: {exc}") from exc
        if message_kind(rec.hello) != "hello":
            raise WireError("the broker's hello record does not hold a hello message")
        return rec


GONE = "gone"
"""The kind of the message an engine publishes on a room's frames subject when it stops publishing the room (a
clean stop, the room closed): broker-internal, never sent to a viewer (docs/scaling.md)."""


def gone_message() -> bytes:
    """The ``gone`` message (``message_kind`` reads its type from the first key, as for every message)."""
    return msgpack.packb({"type": GONE}, use_bin_type=True)


def message_kind(data: bytes) -> str:
    """``pose``, ``status``, ``hello``, ...: read from the encoding's first key (``type``), else decoded."""
    if len(data) > 7 and 0x80 <= data[0] <= 0x8F and data[1:6] == b"\xa4type" and 0xA0 <= data[6] <= 0xBF:
        return data[7:7 + data[6] - 0xA0].decode("ascii", "replace")
    return str(from_wire(data).TYPE)


def pose_sent(data: bytes) -> float | None:
    """A pose's ``sent`` (Unix time) read from its bytes without decoding the rest; None if not found."""
    i = data.find(_SENT)
    if i < 0 or i + len(_SENT) + 8 > len(data):
        return None
    return float(_DOUBLE.unpack_from(data, i + len(_SENT))[0])
