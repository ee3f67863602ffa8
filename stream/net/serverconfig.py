"""The live server's settings (ServerConfig): light to import, so `choreograph serve` checks them before it binds."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from engine.errors import ConfigError

from ..storage.paths import WEB_DIST
from .security import TOKEN_ENV, check_token, is_loopback

DEFAULT_LEAD_S = 0.3
"""How long before a node falls due the engine chooses it: a hop costs 20-60 ms on an idle 2-core machine
and up to about 150 ms with three rooms on a busy one (bench/bench_live.py), and 0.3 s is a whole number of
the replay's 0.1-s blocks. The part of the window not heard yet is predicted anyway; at full latency
(5 s) the window is complete 0.7 s before the node is chosen, so the dance stays that of `choreograph dance`."""


@dataclass(frozen=True)
class ServerConfig:
    """Where to listen, who may connect, and how the stream behaves."""

    host: str = "127.0.0.1"
    port: int = 8765  # 0: any free port
    latency_s: float = 0.0  # 0: live; >= FULL_LATENCY_S: identical to `choreograph dance`
    lead_s: float = DEFAULT_LEAD_S  # the engine chooses a node this long before it falls due (0: when due)
    ingest: bool = False  # the default room accepts publishers on /ingest
    queue_frames: int = 32  # per-subscriber queue (latest frame wins)
    stall_s: float = 2.0  # a subscriber that makes no progress this long while frames wait is closed
    write_limit: int = 2 ** 15  # bytes buffered per connection before frames queue up
    close_timeout_s: float = 2.0
    hop_queue: int = 8  # hops waiting for the engine before sources must wait
    max_subscribers: int = 5000  # over all rooms
    sndbuf: int | None = None  # kernel send buffer per subscriber (smaller: stalls show sooner); None: the OS's
    warm_up: bool = True
    web_root: Path | None = field(default_factory=lambda: WEB_DIST)  # the built viewer served at GET /; None: none
    token: str | None = None  # publishers (/ingest) must present it; required when binding beyond loopback
    subscriber_token: str | None = None  # when set, subscribers (/poses) must present it too
    allowed_origins: tuple[str, ...] | None = None  # browser pages allowed to connect (None: see OriginPolicy)
    max_ingest_message: int = 2 ** 20  # bytes per /ingest message (bigger: closed with 1009)
    max_subscriber_message: int = 4096  # bytes per message a subscriber may send (they need none)
    open_timeout_s: float = 10.0  # the whole HTTP/WebSocket handshake must arrive within this (slow clients)
    rooms_on_demand: bool = False  # a publisher on /ingest/NAME creates room NAME when it does not exist
    room_idle_s: float = 30.0  # an on-demand room closes this long after its publisher left (if none came back)
    max_rooms: int = 16

    def __post_init__(self) -> None:
        if self.latency_s < 0:
            raise ConfigError(f"latency must be >= 0 seconds, got {self.latency_s}")
        if not 0 <= self.lead_s < 1:
            raise ConfigError(f"the engine's lead must be >= 0 and under 1 second, got {self.lead_s}")
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"port {self.port} is out of range")
        check_token(self.token, "the publisher token")
        check_token(self.subscriber_token, "the subscriber token")
        if self.token is None and not is_loopback(self.host):
            raise ConfigError(f"binding {self.host or 'every address'} (beyond loopback) needs a publisher token: "
                              f"give --token T or set {TOKEN_ENV}=T (publishers then send "
                              f"'Authorization: Bearer T' to /ingest); or bind 127.0.0.1")
        for name, v in (("max_ingest_message", self.max_ingest_message),
                        ("max_subscriber_message", self.max_subscriber_message), ("max_rooms", self.max_rooms)):
            if v < 1:
                raise ConfigError(f"{name} must be positive, got {v}")
        if not self.room_idle_s >= 0:
            raise ConfigError(f"the room idle time must be >= 0 seconds, got {self.room_idle_s}")
        if not self.open_timeout_s > 0:
            raise ConfigError(f"the open timeout must be positive, got {self.open_timeout_s}")
