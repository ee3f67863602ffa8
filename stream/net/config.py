"""The network edge's settings: what a server and a relay share (SubscriberConfig), ServerConfig and RelayConfig.

Light to import, so `choreograph serve` and `choreograph relay` check them (and take their defaults) before
anything heavy loads or binds."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from engine.config import check_latency
from engine.errors import ConfigError

from ..storage.paths import WEB_DIST
from .security import TOKEN_ENV, check_token, is_loopback

DEFAULT_LEAD_S = 0.3
"""How long before a node falls due the engine chooses it: a hop costs 20-60 ms on an idle 2-core machine
and up to about 150 ms with three rooms on a busy one (bench/bench_live.py), and 0.3 s is a whole number of
the replay's 0.1-s blocks. The part of the window not heard yet is predicted anyway; at full latency
(5 s) the window is complete 0.7 s before the node is chosen, so the dance stays that of `choreograph dance`."""


def check_port(port: int) -> int:
    """``port`` if it is 0 (any free one) to 65535, else ConfigError."""
    if not 0 <= port <= 65535:
        raise ConfigError(f"port {port} is out of range")
    return port


@dataclass(frozen=True)
class SubscriberConfig:
    """How an edge (the server, a relay) treats its subscribers and connections: the same bounded latest-wins
    queue and stall rule, the same limits, the same subscriber token and browser Origin policy on both."""

    queue_frames: int = 32  # per-subscriber queue (latest frame wins)
    stall_s: float = 2.0  # a subscriber that makes no progress this long while frames wait is closed
    write_limit: int = 2 ** 15  # bytes buffered per connection before frames queue up
    sndbuf: int | None = None  # kernel send buffer per subscriber (smaller: stalls show sooner); None: the OS's
    close_timeout_s: float = 2.0
    max_subscribers: int = 5000  # over all rooms (beyond: HTTP 503)
    max_subscriber_message: int = 4096  # bytes per message a subscriber may send (they need none; bigger: 1009)
    subscriber_token: str | None = None  # when set, subscribers (/poses) must present it
    allowed_origins: tuple[str, ...] | None = None  # browser pages allowed to connect (None: see OriginPolicy)
    open_timeout_s: float = 10.0  # the whole HTTP/WebSocket handshake must arrive within this (slow clients)
    web_root: Path | None = field(default_factory=lambda: WEB_DIST)  # the built viewer served at GET /; None: none

    def __post_init__(self) -> None:
        check_token(self.subscriber_token, "the subscriber token")
        if not self.stall_s > 0:
            raise ConfigError(f"the stall time must be positive, got {self.stall_s}")
        for name, v in (("max_subscribers", self.max_subscribers),
                        ("max_subscriber_message", self.max_subscriber_message)):
            if v < 1:
                raise ConfigError(f"{name} must be positive, got {v}")
        if not self.open_timeout_s > 0:
            raise ConfigError(f"the open timeout must be positive, got {self.open_timeout_s}")


@dataclass(frozen=True)
class ServerConfig(SubscriberConfig):
    """Where the server listens, who may publish, how the stream behaves, and its rooms."""

    host: str = "127.0.0.1"
    port: int = 8765  # 0: any free port
    latency_s: float = 0.0  # 0: live; >= FULL_LATENCY_S: identical to `choreograph dance`
    lead_s: float = DEFAULT_LEAD_S  # the engine chooses a node this long before it falls due (0: when due)
    ingest: bool = False  # the default room accepts publishers on /ingest
    hop_queue: int = 8  # hops waiting for the engine before sources must wait
    warm_up: bool = True
    token: str | None = None  # publishers (/ingest) must present it; required when binding beyond loopback
    max_ingest_message: int = 2 ** 20  # bytes per /ingest message (bigger: closed with 1009)
    rooms_on_demand: bool = False  # a publisher on /ingest/NAME creates room NAME when it does not exist
    room_idle_s: float = 30.0  # an on-demand room closes this long after its publisher left (if none came back)
    max_rooms: int = 16

    def __post_init__(self) -> None:
        super().__post_init__()
        check_latency(self.latency_s)
        if not 0 <= self.lead_s < 1:
            raise ConfigError(f"the engine's lead must be >= 0 and under 1 second, got {self.lead_s}")
        check_port(self.port)
        check_token(self.token, "the publisher token")
        if self.token is None and not is_loopback(self.host):
            raise ConfigError(f"binding {self.host or 'every address'} (beyond loopback) needs a publisher token: "
                              f"give --token T or set {TOKEN_ENV}=T (publishers then send "
                              f"'Authorization: Bearer T' to /ingest); or bind 127.0.0.1")
        for name, v in (("max_ingest_message", self.max_ingest_message), ("max_rooms", self.max_rooms)):
            if v < 1:
                raise ConfigError(f"{name} must be positive, got {v}")
        if not self.room_idle_s >= 0:
            raise ConfigError(f"the room idle time must be >= 0 seconds, got {self.room_idle_s}")


@dataclass(frozen=True)
class RelayConfig(SubscriberConfig):
    """Where a relay listens and how it follows the broker (its subscribers are treated as the server's)."""

    host: str = "127.0.0.1"
    port: int = 8766  # 0: any free port
    join_timeout_s: float = 5.0  # how long a subscriber's handshake may wait for the broker (subscribe + hello)
    linger_s: float = 5.0  # a room's broker subscription outlives its last subscriber this long (0: drop at once)
    behind_frames: int = 8  # messages waiting in a room's broker queue beyond which poses are skipped (latest wins)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_port(self.port)
