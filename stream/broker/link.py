"""Broker mode over NATS: a reconnecting connection, the hello bucket in JetStream KV, and the engine's link."""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import nats
from nats.aio.client import Client as NATS
from nats.errors import Error as NatsError
from nats.errors import NoRespondersError, NoServersError
from nats.js import JetStreamContext
from nats.js.api import KeyValueConfig, StorageType
from nats.js.errors import KeyNotFoundError, NoStreamResponseError
from nats.js.kv import KeyValue

from engine.errors import ConfigError
from engine.wire import Hello

from ..net.fanout import Group, Tap
from ..net.urls import DEFAULT_ROOM
from .subjects import BrokerAddress, HelloRecord, frames_subject, gone_message, hello_bucket, hello_key, new_instance

log = logging.getLogger(__name__)

HELLO_TTL_S = 30.0
"""A hello record not refreshed this long vanishes from the KV bucket (its engine is gone)."""
HELLO_REFRESH_S = 5.0
"""Every hello is re-published (inline and to KV) this often: the relays' sign of life, and the KV TTL's refresh."""
OUTBOX_MESSAGES = 1024
"""Messages waiting for the broker connection before new frames are dropped (statuses and hellos never are)."""
RECONNECT_WAIT_S = 0.5
JS_TIMEOUT_S = 2.0
"""Deadline of one JetStream request (KV get/put/delete). nats-py swallows task cancellation inside its
publish path, so nothing here cancels a task that talks to the broker: loops stop on flags, waits have deadlines."""
START_HINT = ("is nats-server running with JetStream? e.g. `nats-server -a 127.0.0.1 -p 4222 -js -sd DIR` "
              "(Debian: apt-get install nats-server)")


class RoomLike(Protocol):
    """What the link needs of a room (``stream.net.room.Room``)."""

    name: str
    groups: dict[int, Group]

    def hello(self, fps: int) -> Hello: ...


class ServerLike(Protocol):
    """What the link needs of a server (``stream.net.server.ChoreoServer``): its rooms, word of new ones, and word
    of a room's style or mode change."""

    rooms: dict[str, Any]
    room_listeners: list[Any]
    setting_listeners: list[Any]


# ---------------------------------------------------------------------------------------------- connection
async def connect_broker(addr: BrokerAddress, name: str, on_reconnect: Callable[[], None] | None = None,
                         on_disconnect: Callable[[], None] | None = None, attempts: int = 3) -> NATS:
    """Connect (``attempts`` tries per server, else ConfigError saying how to start a broker); once connected
    the client reconnects forever, re-subscribing by itself, and calls ``on_reconnect`` each time."""
    holder: list[NATS] = []

    async def error_cb(exc: Exception) -> None:
        log.warning("%s: broker: %s", name, exc or type(exc).__name__)

    async def disconnected_cb() -> None:
        if holder and not holder[0].is_closed:
            log.warning("%s: lost the broker; reconnecting", name)
        if on_disconnect is not None:
            on_disconnect()

    async def reconnected_cb() -> None:
        url = holder[0].connected_url if holder else None
        log.warning("%s: reconnected to the broker at %s", name, url.netloc if url else "?")
        if on_reconnect is not None:
            on_reconnect()

    try:
        nc = await nats.connect(servers=list(addr.servers), name=name, error_cb=error_cb,
                                disconnected_cb=disconnected_cb, reconnected_cb=reconnected_cb,
                                max_reconnect_attempts=attempts, reconnect_time_wait=RECONNECT_WAIT_S,
                                connect_timeout=2, ping_interval=5, max_outstanding_pings=3, allow_reconnect=True)
    except (NoServersError, OSError, TimeoutError, NatsError) as exc:
        raise ConfigError(f"cannot reach the broker at {addr.display}: {exc or type(exc).__name__}; "
                          f"{START_HINT}") from exc
    holder.append(nc)
    nc.options["max_reconnect_attempts"] = -1  # from now on never give up (nats-py reads it at each reconnect)
    return nc


async def hello_store(js: JetStreamContext, addr: BrokerAddress, create: bool) -> KeyValue | None:
    """The namespace's hello bucket (created when ``create``; None when it does not exist and not ``create``)."""
    from nats.js.errors import BucketNotFoundError

    bucket = hello_bucket(addr.namespace)
    try:
        if create:
            return await js.create_key_value(KeyValueConfig(bucket=bucket, history=1, ttl=HELLO_TTL_S,
                                                            storage=StorageType.FILE,
                                                            description="ChoreoGraph Live: each room's hello"))
        return await js.key_value(bucket)
    except BucketNotFoundError:
        return None
    except (NatsError, TimeoutError) as exc:  # no responders, JetStream disabled, timeout
        raise ConfigError(f"the broker at {addr.display} does not answer JetStream requests "
                          f"({exc or type(exc).__name__}); {START_HINT}") from exc


# ---------------------------------------------------------------------------------------------- engine side
@dataclass
class LinkStats:
    """The engine link's counters (for /healthz)."""

    published: int = 0
    dropped_outbox: int = 0  # frames dropped: the broker connection could not keep up
    dropped_disconnected: int = 0  # frames dropped while the broker was unreachable
    hellos: int = 0
    kv_puts: int = 0
    kv_errors: int = 0
    reconnects: int = 0


@dataclass
class _Tapped:
    room: RoomLike
    taps: list[tuple[Group, Tap]] = field(default_factory=list)


class BrokerLink:
    """The engine's side of broker mode: taps on every room's groups publish each encoded message once.

    A tap never blocks: it appends to a bounded outbox that one task hands to the NATS client. Frames
    are dropped (counted) when the outbox is full or the broker unreachable; statuses and hellos never.
    Each room's hello per fps goes to the KV bucket and inline on the frames subject, after every status
    and every ``HELLO_REFRESH_S``."""

    def __init__(self, server: ServerLike, nc: NATS, kv: KeyValue, addr: BrokerAddress, instance: str | None = None,
                 outbox: int = OUTBOX_MESSAGES, refresh_s: float = HELLO_REFRESH_S) -> None:
        self.server = server
        self.nc = nc
        self.kv = kv
        self.addr = addr
        self.instance = instance or new_instance()
        self.stats = LinkStats()
        self.outbox_max = outbox
        self.refresh_s = refresh_s
        self.closed = False
        self._rooms: dict[str, _Tapped] = {}
        self._outbox: deque[tuple[str, bytes, bool]] = deque()
        self._wake = asyncio.Event()
        self._last_hello: dict[tuple[str, int], bytes] = {}
        self._hello_due: set[str] = set()
        self._force = asyncio.Event()
        self._hello_wake = asyncio.Event()
        self._kv_pending: dict[str, bytes | None] = {}  # key -> record (None: delete)
        self._kv_wake = asyncio.Event()
        self._send_task: asyncio.Task[None] | None = None
        self._hello_task: asyncio.Task[None] | None = None
        self._kv_task: asyncio.Task[None] | None = None

    def _name(self, name: str) -> str:
        return self.addr.room if self.addr.room and name == DEFAULT_ROOM else name

    async def start(self) -> None:
        """Tap every room, put the first hellos (awaited: a late viewer finds them at once), start the tasks."""
        for name, room in dict(self.server.rooms).items():
            self.attach(name, room)
        self.server.room_listeners.append(self._on_room)
        self.server.setting_listeners.append(self._on_setting)
        loop = asyncio.get_running_loop()
        await self._put_pending()  # the KV records first: a relay that sees this instance's inline hello and
        # reads the KV store for a reconnecting viewer must find this instance's record, not the last one's
        self._send_task = loop.create_task(self._send_loop(), name="broker-send")
        self._hello_task = loop.create_task(self._hello_loop(), name="broker-hello")
        self._kv_task = loop.create_task(self._kv_loop(), name="broker-kv")
        log.info("broker link %s: %d room(s) on %s", self.instance, len(self._rooms), self.addr.display)

    def _on_room(self, room: RoomLike, added: bool) -> None:
        if added:
            self.attach(room.name, room)
        else:
            self.detach(room.name)

    def attach(self, name: str, room: RoomLike) -> None:
        """Publish this room (its hellos at once, then every message of its groups)."""
        if self.closed or name in self._rooms:
            return
        t = _Tapped(room)
        for fps, group in room.groups.items():
            tap = self._tap(name, room, fps)
            group.taps.append(tap)
            t.taps.append((group, tap))
        self._rooms[name] = t
        for fps in room.groups:
            self._hello(name, room, fps, force=True)

    def detach(self, name: str) -> None:
        """Stop publishing a room, say so on its frames subjects (relays close its viewers with 1001, as the server
        closes its own) and delete its hellos (late viewers are told there is no such room)."""
        t = self._rooms.pop(name, None)
        if t is None:
            return
        for group, tap in t.taps:
            if tap in group.taps:
                group.taps.remove(tap)
            self._offer(frames_subject(self.addr.namespace, self._name(name), group.fps, self.instance), gone_message(),
                        False)
            self._last_hello.pop((name, group.fps), None)
            self._kv_pending[hello_key(self._name(name), group.fps)] = None
        self._kv_wake.set()

    def _on_setting(self, room: Any) -> None:
        """A room's style or mode changed (its hello says them): the relays get its hellos now, not at the next
        refresh."""
        for name, t in self._rooms.items():
            if t.room is room:
                self._hello_due.add(name)
                self._hello_wake.set()

    def _tap(self, name: str, room: RoomLike, fps: int) -> Tap:
        subject = frames_subject(self.addr.namespace, self._name(name), fps, self.instance)
        loop = asyncio.get_running_loop()

        def tap(data: bytes, is_frame: bool) -> None:
            self._offer(subject, data, is_frame)
            if not is_frame:  # a status: the hello as of now right behind it, and again once the state settled
                self._hello(name, room, fps)
                self._hello_due.add(name)
                loop.call_soon(self._hello_wake.set)

        return tap

    def _offer(self, subject: str, data: bytes, is_frame: bool) -> None:
        if self.closed:
            return
        if is_frame and len(self._outbox) >= self.outbox_max:
            self.stats.dropped_outbox += 1
            return
        self._outbox.append((subject, data, is_frame))
        self._wake.set()

    def _hello(self, name: str, room: RoomLike, fps: int, force: bool = False) -> None:
        try:
            data = room.hello(fps).to_wire()
        except Exception:  # a bug in the room must not stop the stream
            log.exception("cannot make the hello of room %s at %d fps", name, fps)
            return
        key = (name, fps)
        if not force and self._last_hello.get(key) == data:
            return
        self._last_hello[key] = data
        self.stats.hellos += 1
        published = self._name(name)
        self._offer(frames_subject(self.addr.namespace, published, fps, self.instance), data, False)
        self._kv_pending[hello_key(published, fps)] = HelloRecord(self.instance, data, time.time()).pack()
        self._kv_wake.set()

    def on_reconnect(self) -> None:
        """The broker came back: re-put every hello at once (the bucket may have lost it, relays may have missed it)."""
        self.stats.reconnects += 1
        self._force.set()
        self._hello_wake.set()

    async def _send_loop(self) -> None:
        nc = self.nc
        while True:
            await self._wake.wait()
            self._wake.clear()
            while self._outbox:
                subject, data, is_frame = self._outbox.popleft()
                if is_frame and not nc.is_connected:
                    self.stats.dropped_disconnected += 1
                    continue
                try:
                    await nc.publish(subject, data)  # appends to the client's buffer; its flusher writes
                    self.stats.published += 1
                except NatsError as exc:  # reconnect buffer full, or closed
                    if is_frame:
                        self.stats.dropped_disconnected += 1
                    else:
                        log.warning("broker: a status or hello was lost: %s", exc or type(exc).__name__)
            if self.closed and not self._outbox:
                return

    async def _hello_loop(self) -> None:
        loop = asyncio.get_running_loop()
        due = loop.time() + self.refresh_s
        while True:
            try:
                await asyncio.wait_for(self._hello_wake.wait(), max(0.0, due - loop.time()))
            except TimeoutError:
                pass
            self._hello_wake.clear()
            force = self._force.is_set() or loop.time() >= due
            self._force.clear()
            if force:
                due = loop.time() + self.refresh_s
            names = list(self._rooms) if force else list(self._hello_due)
            self._hello_due.clear()
            for name in names:
                t = self._rooms.get(name)
                if t is not None:
                    for fps in t.room.groups:
                        self._hello(name, t.room, fps, force=force)

    async def _kv_loop(self) -> None:
        while not self.closed:
            await self._kv_wake.wait()
            self._kv_wake.clear()
            if not self.closed:
                await self._put_pending()

    async def _put_pending(self) -> None:
        while self._kv_pending:
            key, rec = next(iter(self._kv_pending.items()))
            try:
                if rec is None:
                    await self.kv.delete(key)
                else:
                    await self.kv.put(key, rec)
                    self.stats.kv_puts += 1
            # a broker without the bucket (a new node, lost storage): make it again (nats-py 2.17 says
            # NoStreamResponseError for a put to a missing stream, older ones NoRespondersError)
            except (NoRespondersError, NoStreamResponseError):
                self.stats.kv_errors += 1
                await self._recreate_bucket()
            except (NatsError, TimeoutError, KeyNotFoundError) as exc:  # broker away: the next refresh puts it again
                self.stats.kv_errors += 1
                log.debug("hello %s not stored: %s", key, exc or type(exc).__name__)
            if key in self._kv_pending and self._kv_pending[key] is rec:  # unless a newer one came meanwhile
                del self._kv_pending[key]

    async def _recreate_bucket(self) -> None:
        try:
            kv = await hello_store(self.nc.jetstream(timeout=JS_TIMEOUT_S), self.addr, create=True)
        except (ConfigError, NatsError, TimeoutError) as exc:
            log.warning("cannot re-create the hello bucket: %s", exc)
            return
        if kv is not None:
            self.kv = kv
            self._force.set()

    def health(self) -> dict[str, Any]:
        """Counters and state for the server's /healthz."""
        url = self.nc.connected_url
        return {"broker": self.addr.display, "connected": self.nc.is_connected,
                "connected_url": url.netloc if url else None, "namespace": self.addr.namespace,
                "instance": self.instance, "rooms": sorted(self._name(n) for n in self._rooms),
                "outbox": len(self._outbox), **self.stats.__dict__}

    async def close(self, timeout_s: float = 2.0) -> None:
        """Untap every room, delete its hellos, send what is queued, close the connection; idempotent."""
        if self.closed:
            return
        for name in list(self._rooms):
            self.detach(name)
        if self._on_room in self.server.room_listeners:
            self.server.room_listeners.remove(self._on_room)
        if self._on_setting in self.server.setting_listeners:
            self.server.setting_listeners.remove(self._on_setting)
        self.closed = True
        self._wake.set()
        self._kv_wake.set()
        if self._hello_task is not None:
            self._hello_task.cancel()  # no broker I/O in it: cancelling is safe
        loops = [t for t in (self._send_task, self._kv_task) if t is not None]
        if loops:  # the send loop empties the outbox first; the KV loop ends after its current request
            await asyncio.wait(loops, timeout=timeout_s)
        if self.nc.is_connected:
            await self._put_pending()  # the deletes of every room's hellos (each request has its own deadline)
            try:
                await self.nc.flush(timeout=max(1, int(timeout_s)))
            except (NatsError, TimeoutError) as exc:
                log.warning("broker link closed with messages unsent: %s", exc or type(exc).__name__)
        await self.nc.close()
        for t in loops:
            if not t.done():
                t.cancel()


async def attach_broker(server: Any, url: str, namespace: str | None = None) -> BrokerLink:
    """Publish ``server``'s rooms to the broker at ``url`` (see BrokerAddress); call after ``server.start()``,
    and ``await link.close()`` on shutdown. ConfigError when the broker is unreachable or has no JetStream."""
    addr = BrokerAddress.parse(url, namespace)
    instance = new_instance()
    links: list[BrokerLink] = []

    def reconnected() -> None:
        if links:
            links[0].on_reconnect()

    nc = await connect_broker(addr, f"choreograph-engine-{instance}", on_reconnect=reconnected)
    try:
        kv = await hello_store(nc.jetstream(timeout=JS_TIMEOUT_S), addr, create=True)
    except ConfigError:
        await nc.close()
        raise
    assert kv is not None
    link = BrokerLink(server, nc, kv, addr, instance)
    links.append(link)
    await link.start()
    return link
