"""The relay: a stateless edge that serves /poses[/ROOM] from the broker with the server's own fan-out."""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import time
from collections import deque
from http import HTTPStatus
from typing import Any
from urllib.parse import urlsplit

from nats.aio.client import Client as NATS
from nats.aio.msg import Msg
from nats.aio.subscription import Subscription
from nats.errors import Error as NatsError
from nats.js.errors import KeyNotFoundError
from nats.js.kv import KeyValue
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode
from websockets.http11 import Request, Response

from engine.errors import ConfigError
from engine.wire import Hello, WireError, from_wire

from ..net.admission import Admission, fps_refusal
from ..net.config import RelayConfig
from ..net.fanout import FanoutStats, Group, attend, query_fps, set_sndbuf
from ..net.prometheus import relay_text
from ..net.security import install_redaction
from ..net.urls import address, check_room_name, room_path
from ..net.web import StaticFiles, text_response
from ..timings import percentiles_ms
from .link import JS_TIMEOUT_S, connect_broker, hello_store
from .subjects import GONE, BrokerAddress, HelloRecord, frames_filter, hello_key, is_instance, message_kind, pose_sent

log = logging.getLogger(__name__)
ENGINE_SILENT_S = 15.0
"""A feed's engine heard from neither frames nor hellos for this long (three of its 5-s hello refreshes) is taken
for dead: another engine's hello is adopted whatever its id sorts as."""


class Feed:
    """One room at one fps on this relay: its broker subscription, its engine's latest hello, its subscribers."""

    def __init__(self, room: str, fps: int) -> None:
        self.room = room
        self.fps = fps
        self.group = Group(fps)
        self.instance: str | None = None  # the engine instance whose frames go out
        self.hello: bytes | None = None
        self.hello_gen = 0  # inline hellos taken (a KV read started before one is older than it)
        self.refs = 0  # subscribers joined or joining
        self.sub: Subscription | None = None
        self.lock = asyncio.Lock()
        self.last_seen = 0.0  # monotonic time of the engine's latest message
        self.forwarded = 0
        self.statuses = 0
        self.foreign = 0  # messages of another engine instance, dropped
        self.skipped = 0  # poses skipped because this relay fell behind the broker
        self.restarts = 0
        self.retired = False
        self.gone: str | None = None  # an engine instance that said it stopped publishing the room

    def engine_silent(self) -> bool:
        """No message of the feed's engine for ``ENGINE_SILENT_S`` (or none yet): taken for dead."""
        return not self.last_seen or time.monotonic() - self.last_seen > ENGINE_SILENT_S

    def health(self) -> dict[str, Any]:
        return {"room": self.room, "fps": self.fps, "viewers": len(self.group.subs), "instance": self.instance,
                "engine_seen_s_ago": None if not self.last_seen else round(time.monotonic() - self.last_seen, 3),
                "frames_forwarded": self.forwarded, "statuses_forwarded": self.statuses,
                "foreign_dropped": self.foreign, "behind_skipped": self.skipped, "engine_restarts": self.restarts}


class Relay:
    """``start`` connects to the broker and listens; subscribers of a room make it subscribe, the last one leaving
    unsubscribes; every message of the room's engine is offered unchanged through the room's Group.

    ``/healthz`` and ``/metrics`` call the subscribers "viewers" (their published names)."""

    def __init__(self, broker: BrokerAddress, cfg: RelayConfig | None = None) -> None:
        self.broker = broker
        self.cfg = cfg or RelayConfig()
        self.admission = Admission(self.cfg, "relay")
        self.stats = FanoutStats()
        self.feeds: dict[tuple[str, int], Feed] = {}
        self.static = StaticFiles(self.cfg.web_root)
        self.state = "starting"
        self.started_at = time.monotonic()
        self.broker_latency_ms: deque[float] = deque(maxlen=8192)  # engine publish -> relay offer, recent frames
        self.broker_reconnects = 0
        self.engine_restarts = 0  # engine instances that replaced another on a feed
        self.skipped = 0  # poses skipped because the relay fell behind the broker (all feeds)
        self.nc: NATS | None = None
        self._kv: KeyValue | None = None
        self._server: Server | None = None
        self._port: int | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._changed = asyncio.Condition()
        self.stopped = asyncio.Event()

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        """Connect to the broker, then listen (token values never reach the logs)."""
        install_redaction()
        self.nc = await connect_broker(self.broker, f"choreograph-relay-{self.cfg.host}:{self.cfg.port}",
                                       on_reconnect=self._on_reconnect)
        try:
            self._server = await serve(self._handler, self.cfg.host, self.cfg.port, process_request=self._http,
                                       **self.admission.serve_options())
        except OSError:
            await self.nc.close()
            raise
        self._port = int(self._server.sockets[0].getsockname()[1])
        self.state = "running"

    @property
    def port(self) -> int:
        assert self._port is not None, "relay not started"
        return self._port

    def url(self, path: str = "/poses") -> str:
        return address(self.cfg.host, self.port, path)

    async def stop(self) -> None:
        """Close every subscriber with 1001, drop the broker subscriptions and connection; idempotent."""
        if self.state == "stopping":
            await self.stopped.wait()
            return
        self.state = "stopping"
        log.info("relay stopping: closing %d subscriber(s)", self.n_subscribers)
        if self._server is not None:
            self._server.close(close_connections=True, code=CloseCode.GOING_AWAY, reason="relay shutting down")
            await self._server.wait_closed()
        tasks = list(self._tasks)
        for t in tasks:
            t.cancel()  # nats-py may swallow it (see broker.JS_TIMEOUT_S): wait a bounded time only
        if tasks:
            await asyncio.wait(tasks, timeout=self.cfg.close_timeout_s)
        if self.nc is not None:
            await self.nc.close()
        self.stopped.set()

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # ------------------------------------------------------------------ HTTP
    async def _http(self, connection: ServerConnection, request: Request) -> Response | None:
        url = urlsplit(request.path)
        head, name = room_path(url.path)
        if url.path == "/healthz":
            return text_response(HTTPStatus.OK, json.dumps(self.health()), "application/json")
        if url.path == "/metrics":
            return text_response(HTTPStatus.OK, self.metrics_text(), "text/plain; version=0.0.4")
        if head == "poses":
            if name is None:
                return text_response(HTTPStatus.BAD_REQUEST, "use /poses or /poses/ROOM\n")
            refused = self.admission.subscriber(request.headers, url.query, self.state, self.state == "running",
                                                self.n_subscribers)
            if refused is not None:
                return refused
            try:
                room = check_room_name(name)
            except ConfigError as exc:
                return text_response(HTTPStatus.BAD_REQUEST, f"{exc}\n")
            refused = fps_refusal(url.query)
            if refused is not None:
                return refused
            feed = self._feed(room, query_fps(url.query) or 20)
            feed.refs += 1  # held while the handshake waits, so the feed is not retired under it
            try:
                ready = await self._ready(feed)
            finally:
                self._release(feed)
            if ready is not None:
                return text_response(ready[0], ready[1])
            return None
        if head == "audio":
            return text_response(HTTPStatus.NOT_FOUND,
                                 "a relay serves no audio: the engine's server does (GET /audio)\n")
        page = self.static.response(url.path)
        if page is not None:
            return page
        return text_response(HTTPStatus.NOT_FOUND, "try /, /poses[/ROOM]?fps=20|30|60, /healthz or /metrics\n")

    async def _handler(self, ws: ServerConnection) -> None:
        assert ws.request is not None
        url = urlsplit(ws.request.path)
        room = room_path(url.path)[1]
        assert room is not None  # _http lets only /poses and /poses/ROOM through
        feed = self._feed(room, query_fps(url.query) or 20)
        feed.refs += 1
        try:
            if feed.hello is None and await self._ready(feed) is not None:
                await ws.close(CloseCode.TRY_AGAIN_LATER, "the room is not available; try again later")
                return
            await self._serve_subscriber(ws, feed)
        finally:
            self._release(feed)

    async def _serve_subscriber(self, ws: ServerConnection, feed: Feed) -> None:
        set_sndbuf(ws, self.cfg.sndbuf)
        instance, hello = feed.instance, feed.hello
        assert hello is not None
        try:
            await ws.send(hello)
        except ConnectionClosed:
            return
        if feed.instance != instance:  # the engine restarted while the hello was going out
            await ws.close(CloseCode.SERVICE_RESTART, "engine restarted: reconnect")
            return
        await attend(ws, feed.group, self.stats, self.cfg, self._notify)

    # ------------------------------------------------------------------ feeds
    def _feed(self, room: str, fps: int) -> Feed:
        feed = self.feeds.get((room, fps))
        if feed is None:
            feed = self.feeds[(room, fps)] = Feed(room, fps)
        return feed

    async def _ready(self, feed: Feed) -> tuple[HTTPStatus, str] | None:
        """Subscribe the feed and get its hello; None when it has one, else the HTTP status and reason why not."""
        try:
            async with asyncio.timeout(self.cfg.join_timeout_s):
                async with feed.lock:
                    if feed.sub is None and not feed.retired:
                        assert self.nc is not None
                        feed.sub = await self.nc.subscribe(frames_filter(self.broker.namespace, feed.room, feed.fps),
                                                           cb=functools.partial(self._on_msg, feed))
                        # subscribed at the broker before the KV read: no hello can fall between the two
                        await self.nc.flush(timeout=max(1, int(self.cfg.join_timeout_s)))
                        log.info("subscribed to room %s at %d fps", feed.room, feed.fps)
                    if feed.hello is None:
                        await self._fetch(feed)
        except (TimeoutError, NatsError) as exc:
            log.warning("room %s at %d fps: broker: %s", feed.room, feed.fps, exc or type(exc).__name__)
            return HTTPStatus.SERVICE_UNAVAILABLE, "the broker does not answer; try again later\n"
        if feed.hello is None:
            return HTTPStatus.NOT_FOUND, f"no engine publishes room {feed.room!r} on the broker\n"
        return None

    async def _fetch(self, feed: Feed) -> None:
        """Read the feed's hello record from the KV bucket (the engine's latest, for a first or a late subscriber)."""
        if self._kv is None:
            assert self.nc is not None
            try:
                self._kv = await hello_store(self.nc.jetstream(timeout=JS_TIMEOUT_S), self.broker, create=False)
            except ConfigError as exc:
                raise NatsError(str(exc)) from exc
            if self._kv is None:
                return  # no engine has ever published in this namespace
        gen = feed.hello_gen
        try:
            entry = await self._kv.get(hello_key(feed.room, feed.fps))
        except KeyNotFoundError:
            return
        if entry.value is None:
            return
        try:
            rec = HelloRecord.unpack(entry.value)
        except WireError as exc:
            log.warning("room %s: %s", feed.room, exc)
            return
        if rec.instance == feed.gone:  # its record outlived the engine's goodbye by a moment: not served again
            return
        if feed.hello_gen == gen or rec.instance != feed.instance:
            age = max(0.0, time.time() - rec.at) if rec.at > 0 else 0.0  # the record's, not this moment's
            self._adopt(feed, rec.instance, rec.hello, seen=time.monotonic() - age)

    def _adopt(self, feed: Feed, instance: str, hello: bytes, seen: float | None = None) -> bool:
        """Take a hello of ``instance``: the feed's engine, or a later-started one (its subscribers then reconnect
        with 1012: they get the new engine's hello), or any other once the feed's engine has been silent for
        ``ENGINE_SILENT_S`` (a dead engine whose clock ran ahead must not hold the room). A hello that does not
        decode, or an instance id not of the engines' form, is dropped. ``seen``: when the hello was sent
        (time.monotonic(); default now)."""
        if not is_instance(instance):
            log.warning("room %s: dropped a hello of %r, not an engine's id", feed.room, instance[:40])
            return False
        try:
            if not isinstance(from_wire(hello), Hello):
                raise WireError("not a hello")
        except WireError as exc:
            log.warning("room %s: dropped a hello that does not decode: %s", feed.room, exc)
            return False
        if feed.instance is not None and instance != feed.instance:
            # an older engine's: the later start owns the room, unless the feed's engine has gone silent
            if instance < feed.instance and not feed.engine_silent():
                feed.foreign += 1
                return False
            feed.restarts += 1
            self.engine_restarts += 1
            log.warning("room %s at %d fps: engine %s replaced %s; %d subscriber(s) reconnect", feed.room, feed.fps,
                        instance, feed.instance, len(feed.group.subs))
            for sub in list(feed.group.subs):
                sub.close(CloseCode.SERVICE_RESTART, "engine restarted: reconnect")
        feed.instance = instance
        feed.hello = hello
        feed.last_seen = time.monotonic() if seen is None else seen
        return True

    async def _on_msg(self, feed: Feed, msg: Msg) -> None:
        subject, data = msg.subject, msg.data
        instance = subject[subject.rfind(".") + 1:]
        try:
            kind = message_kind(data)
        except WireError as exc:
            log.warning("room %s: dropped a message that is not ours: %s", feed.room, exc)
            return
        if kind == "hello":
            feed.hello_gen += 1
            if self._adopt(feed, instance, data) and feed.gone == instance:
                feed.gone = None  # the engine publishes the room again
            return
        if kind == GONE:
            if instance == feed.instance:
                self._engine_gone(feed)
            return
        if instance != feed.instance:
            feed.foreign += 1
            if is_instance(instance) and (feed.instance is None or instance > feed.instance or feed.engine_silent()):
                self._spawn(self._resync(feed))  # its hello comes inline too; the KV may have it already
            return
        feed.last_seen = time.monotonic()
        if kind == "pose":
            sent = pose_sent(data)
            if sent is not None:
                self.broker_latency_ms.append((time.time() - sent) * 1000.0)
            sub = feed.sub
            if sub is not None and sub.pending_msgs > self.cfg.behind_frames:  # this relay fell behind: skip to
                feed.skipped += 1  # the newest, as a slow subscriber's queue does (they see a seq gap)
                self.skipped += 1
                return
            feed.forwarded += 1
            feed.group.publish_bytes(data, True)
        else:
            feed.statuses += 1
            feed.group.publish_bytes(data, False)

    def _engine_gone(self, feed: Feed) -> None:
        """The feed's engine stopped publishing the room: its viewers are closed with 1001, as the engine's own
        are, and new ones get 404 until an engine publishes it again."""
        log.info("room %s at %d fps: engine %s stopped; %d subscriber(s) closed", feed.room, feed.fps, feed.instance,
                 len(feed.group.subs))
        feed.gone, feed.instance, feed.hello, feed.last_seen = feed.instance, None, None, 0.0
        for sub in list(feed.group.subs):
            sub.close(CloseCode.GOING_AWAY, "the engine stopped publishing this room")

    async def _resync(self, feed: Feed) -> None:
        if feed.lock.locked() or feed.retired:
            return
        async with feed.lock:
            try:
                await self._fetch(feed)
            except (NatsError, TimeoutError) as exc:
                log.debug("room %s: cannot read its hello: %s", feed.room, exc)

    def _on_reconnect(self) -> None:
        """The broker came back (nats-py re-subscribed): re-read every feed's hello (an engine may have restarted)."""
        self.broker_reconnects += 1
        self._kv = None
        for feed in list(self.feeds.values()):
            self._spawn(self._resync(feed))

    def _release(self, feed: Feed) -> None:
        feed.refs -= 1
        if feed.refs <= 0 and not feed.group.subs:
            self._spawn(self._retire_later(feed))

    async def _retire_later(self, feed: Feed) -> None:
        if self.cfg.linger_s > 0:
            await asyncio.sleep(self.cfg.linger_s)  # a grace period, not a synchronisation: rejoins reuse the feed
        if feed.refs > 0 or feed.group.subs or feed.retired or self.feeds.get((feed.room, feed.fps)) is not feed:
            return
        feed.retired = True
        del self.feeds[(feed.room, feed.fps)]
        async with feed.lock:
            if feed.sub is not None:
                try:
                    await feed.sub.unsubscribe()
                except NatsError as exc:
                    log.debug("unsubscribe room %s: %s", feed.room, exc)
                feed.sub = None
        log.info("unsubscribed from room %s at %d fps (no subscribers)", feed.room, feed.fps)
        await self._notify()

    async def _notify(self) -> None:
        async with self._changed:
            self._changed.notify_all()

    async def wait_for(self, predicate: Any) -> None:
        """Wait until ``predicate(relay)`` holds (checked whenever subscribers or feeds change)."""
        async with self._changed:
            await self._changed.wait_for(lambda: predicate(self))

    # ------------------------------------------------------------------ health and metrics
    @property
    def n_subscribers(self) -> int:
        return sum(len(f.group.subs) for f in self.feeds.values())

    def broker_latency_percentiles(self) -> dict[str, float | None]:
        return percentiles_ms(self.broker_latency_ms, digits=3)

    def health(self) -> dict[str, Any]:
        nc = self.nc
        url = nc.connected_url if nc is not None else None
        return {"role": "relay", "state": self.state, "viewers": self.n_subscribers,
                "broker": {"servers": list(self.broker.servers), "namespace": self.broker.namespace,
                           "connected": bool(nc and nc.is_connected), "connected_url": url.netloc if url else None,
                           "reconnects": self.broker_reconnects},
                "feeds": [f.health() for f in sorted(self.feeds.values(), key=lambda f: (f.room, f.fps))],
                "frames_sent": self.stats.frames_sent, "frames_dropped": self.stats.frames_dropped,
                "subscribers_closed_stalled": self.stats.closed_stalled, "viewers_total": self.stats.subscribers_total,
                "engine_restarts": self.engine_restarts, "frames_skipped_behind": self.skipped,
                "refused": dict(self.admission.refused),
                "broker_latency_ms": self.broker_latency_percentiles(),
                "uptime_s": round(time.monotonic() - self.started_at, 3)}

    def metrics_text(self) -> str:
        return relay_text(self.health())
