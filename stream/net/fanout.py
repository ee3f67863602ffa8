"""Fan-out to subscribers: one encoding per frame, a bounded latest-wins queue per subscriber, stall closing."""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qs

from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode, Frame, Opcode
from websockets.protocol import State

from engine.wire import POSE_FPS, Message, to_wire

from .config import SubscriberConfig

log = logging.getLogger(__name__)


@dataclass
class FanoutStats:
    """Counters shared by every subscriber (read by /healthz and /metrics)."""

    frames_sent: int = 0
    frames_dropped: int = 0
    status_sent: int = 0
    closed_stalled: int = 0
    subscribers_total: int = 0


def ws_frame(data: bytes) -> bytes:
    """``data`` as one binary WebSocket frame as a server sends it (unmasked, no extensions: compression
    is never negotiated), so the same bytes go to every connection."""
    return Frame(Opcode.BINARY, data).serialize(mask=False)


STATUS_KEEP = 8
"""Statuses a slow subscriber's queue holds at most (a stream sends a few: started, silent, playing, ended)."""


class Subscriber:
    """One /poses connection.

    A frame goes straight into the connection's write buffer while it is idle and below the write
    limit; otherwise into a bounded queue where the newest frame pushes out the oldest frame (counted as
    dropped), drained by this subscriber's own sender task. A status (started, silent, playing, ended, ...)
    waits in the same queue, in order, but frames never push it out: a slow subscriber loses poses, not the
    news that the stream ended (at most STATUS_KEEP statuses wait; past that the oldest goes). A subscriber
    that makes no progress for ``stall_s`` while messages wait is closed with 1008; it never delays the others.
    """

    def __init__(self, ws: ServerConnection, fps: int, stats: FanoutStats, queue_frames: int = 32,
                 stall_s: float = 2.0, write_limit: int = 2 ** 15) -> None:
        self.ws = ws
        self.fps = fps
        self.stats = stats
        self.queue: deque[tuple[bytes, bool]] = deque()  # (message, is_frame), in the order offered
        self.queue_frames = max(1, queue_frames)
        self._queued_frames = 0
        self.stall_s = stall_s
        self.write_limit = write_limit
        self.dropped = 0
        self.sent = 0
        self.closing = False
        self._sending = False
        self._wake = asyncio.Event()
        self._progress_at = time.monotonic()
        self._queued_at = 0.0
        self._task: asyncio.Task[None] | None = None
        self._close_task: asyncio.Task[None] | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._sender(), name=f"subscriber-{id(self):x}")

    def offer(self, data: bytes, is_frame: bool = True, wire: bytes | None = None, now: float | None = None) -> bool:
        """Hand over one encoded message (never blocks); ``wire``: the same message already framed by
        ``ws_frame`` (a group frames each message once for all its subscribers); ``now``: time.monotonic(),
        when the caller has it. True when it went straight into the connection's buffer (not counted here then:
        the caller counts those, once per message; see ``Group.publish_bytes``)."""
        transport = self.ws.transport
        if self.closing or transport is None or transport.is_closing():  # gone: its handler unregisters it soon
            return False
        if now is None:
            now = time.monotonic()
        if not self.queue and not self._sending and transport.get_write_buffer_size() <= self.write_limit:
            # what websockets' broadcast() does, without framing the message again for every connection
            ws = self.ws
            if ws.protocol.state is State.OPEN and ws.send_in_progress is None:
                transport.write(ws_frame(data) if wire is None else wire)
            self._progress_at = now
            self.sent += is_frame
            return True
        if not self.queue:
            self._queued_at = now
        if is_frame and self._queued_frames >= self.queue_frames:
            self._drop_oldest(True)
            self.dropped += 1
            self.stats.frames_dropped += 1
        elif not is_frame and len(self.queue) - self._queued_frames >= STATUS_KEEP:
            self._drop_oldest(False)
        self.queue.append((data, is_frame))
        self._queued_frames += is_frame
        self._wake.set()
        if now - max(self._progress_at, self._queued_at) > self.stall_s:
            self.close(CloseCode.POLICY_VIOLATION, "stalled: not reading")
        return False

    def _drop_oldest(self, frame: bool) -> None:
        """Take the oldest queued frame (``frame``) or status out of the queue (statuses are rare, frames the
        most of it: the search stops at once in practice)."""
        for i, (_, is_frame) in enumerate(self.queue):
            if is_frame == frame:
                del self.queue[i]
                self._queued_frames -= frame
                return

    def _count(self, is_frame: bool) -> None:
        if is_frame:
            self.sent += 1
            self.stats.frames_sent += 1
        else:
            self.stats.status_sent += 1

    async def _sender(self) -> None:
        try:
            while not self.closing:
                await self._wake.wait()
                self._wake.clear()
                while self.queue and not self.closing:
                    data, is_frame = self.queue.popleft()
                    self._queued_frames -= is_frame
                    self._sending = True
                    try:
                        await self.ws.send(data)
                    finally:
                        self._sending = False
                    self._progress_at = time.monotonic()
                    self._count(is_frame)
        except ConnectionClosed:
            pass

    def close(self, code: int, reason: str) -> None:
        """Close (in the background); the handler sees the connection end and unregisters it."""
        if self.closing:
            return
        self.closing = True
        self.queue.clear()
        self._queued_frames = 0
        if code == CloseCode.POLICY_VIOLATION:
            self.stats.closed_stalled += 1
            log.warning("closing stalled subscriber %s (%d frames dropped)", self.ws.remote_address, self.dropped)
        self._close_task = asyncio.get_running_loop().create_task(self.ws.close(code, reason))

    async def finish(self) -> None:
        """Stop the sender task (after the connection closed)."""
        self.closing = True
        self._wake.set()
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        if self._close_task is not None:
            await asyncio.gather(self._close_task, return_exceptions=True)


Tap = Callable[[bytes, bool], None]
"""Something besides subscribers that takes every encoded message of a group (data, is_frame), e.g. a
broker publisher; it must not block (it runs on the event loop, inside the pacer)."""


def query_fps(query: str) -> int | None:
    """The frame rate a /poses URL's query asks for (default 20); None when it is not one of POSE_FPS."""
    vals = parse_qs(query).get("fps", ["20"])
    try:
        fps = int(vals[-1])
    except ValueError:
        return None
    return fps if fps in POSE_FPS else None


def set_sndbuf(ws: ServerConnection, nbytes: int | None) -> None:
    """Set the connection's kernel send buffer (None: leave the OS's)."""
    sock = ws.transport.get_extra_info("socket") if ws.transport is not None and nbytes is not None else None
    if sock is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, nbytes)


async def attend(ws: ServerConnection, group: Group, stats: FanoutStats, cfg: SubscriberConfig,
                 on_change: Callable[[], Awaitable[None]]) -> None:
    """Serve one subscriber whose hello went out: its Subscriber joins ``group`` until the connection closes
    (reading it notices the close and enforces the size limit; subscribers send nothing we need), with the
    queue, stall rule and write limit of ``cfg``. ``on_change`` is awaited after it joins and after it left."""
    sub = Subscriber(ws, group.fps, stats, cfg.queue_frames, cfg.stall_s, cfg.write_limit)
    sub.start()
    group.subs.add(sub)
    stats.subscribers_total += 1
    await on_change()
    try:
        async for _ in ws:
            pass
    except ConnectionClosed:
        pass
    finally:
        group.subs.discard(sub)
        await sub.finish()
        await on_change()


class _Subscribers(set[Subscriber]):
    """A group's subscribers: a set that tells its group when it changes."""

    def __init__(self, changed: Callable[[], None]) -> None:
        super().__init__()
        self._changed = changed

    def add(self, sub: Subscriber) -> None:
        super().add(sub)
        self._changed()

    def discard(self, sub: object) -> None:
        super().discard(sub)
        self._changed()

    def remove(self, sub: Subscriber) -> None:
        super().remove(sub)
        self._changed()


class _Taps(list[Tap]):
    """A group's taps: a list that tells its group when one is added or removed."""

    def __init__(self, changed: Callable[[], None]) -> None:
        super().__init__()
        self._changed = changed

    def append(self, tap: Tap) -> None:
        super().append(tap)
        self._changed()

    def remove(self, tap: Tap) -> None:
        super().remove(tap)
        self._changed()


class Group:
    """The subscribers at one frame rate and its taps: the frame sink of a room's pipeline at that rate
    (``stream.live.pipeline.FrameSink``; the pipeline counts the frames' ``seq``)."""

    def __init__(self, fps: int) -> None:
        self.fps = fps
        self.subs: set[Subscriber] = _Subscribers(self._changed)
        self.taps: list[Tap] = _Taps(self._changed)
        self._change = asyncio.Event()
        self._snapshot: tuple[Subscriber, ...] | None = None
        self._active_since: float | None = None

    @property
    def active(self) -> bool:
        """Someone takes this group's messages (a subscriber or a tap): frames are worth encoding."""
        return bool(self.subs or self.taps)

    @property
    def active_since(self) -> float | None:
        """``time.monotonic()`` when the group last became active (None while it is not; kept by ``_changed``)."""
        return self._active_since

    def _changed(self) -> None:
        if not self.active:
            self._active_since = None
        elif self._active_since is None:
            self._active_since = time.monotonic()
        self._snapshot = None
        self._change.set()
        self._change = asyncio.Event()

    async def wait_change(self, *also: Awaitable[Any]) -> None:
        """Wait until a subscriber or tap comes or goes, or one of ``also`` is done (the rest are cancelled)."""
        waits = [asyncio.ensure_future(a) for a in (self._change.wait(), *also)]
        try:
            await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waits:
                w.cancel()

    def publish(self, msg: Message, is_frame: bool = True) -> None:
        """Encode once and offer to every subscriber and tap."""
        if not self.active:
            return
        self.publish_bytes(to_wire(msg), is_frame)

    def publish_bytes(self, data: bytes, is_frame: bool = True) -> None:
        """Offer an already encoded message (a relay forwards the engine's bytes unchanged)."""
        if self.subs:
            wire, now = ws_frame(data), time.monotonic()
            went = 0
            for s in self._members():
                went += s.offer(data, is_frame, wire, now)
            if went:
                stats = next(iter(self.subs)).stats  # one FanoutStats per room or relay
                if is_frame:
                    stats.frames_sent += went
                else:
                    stats.status_sent += went
        for tap in list(self.taps):
            tap(data, is_frame)

    def _members(self) -> tuple[Subscriber, ...]:
        """The subscribers as a tuple, made again only after they changed (not once per message)."""
        if self._snapshot is None:
            self._snapshot = tuple(self.subs)
        return self._snapshot
