"""Network abuse on a real server: junk, oversized, unknown messages, non-readers, churn, limits, resets, slow-loris."""

from __future__ import annotations

import asyncio
import os
import random
import socket
import struct
import threading
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

import msgpack
import numpy as np
import pytest
from conftest import closes_observed
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from engine.choreography.choreographer import EngineConfig
from engine.wire import PROTOCOL_VERSION, AudioBlock, AudioEnd, AudioFormat, Hello, Message, Pose, Status, from_wire
from stream.live.clock import Clock
from stream.live.sources import ReplaySource
from stream.net.config import ServerConfig
from stream.net.publisher import WebSocketSink
from stream.net.server import ChoreoServer

pytestmark = pytest.mark.slow
RATE = 20.0  # the clock runs 20x faster than real time
SR = 24_000
FORMAT = AudioFormat(sample_rate=SR, channels=1, name="abuse").to_wire()
KEY = "dGhlIHNhbXBsZSBub25jZQ=="  # RFC 6455's sample key: the handshakes are deterministic


@asynccontextmanager
async def running(loaded, **cfg: Any) -> AsyncIterator[ChoreoServer]:
    """A server on a free port, not warmed up, with a small K (these tests are about sockets, not dances)."""
    cfg.setdefault("warm_up", False)
    server = ChoreoServer(loaded, EngineConfig(k=64), ServerConfig(port=0, **cfg), Clock(RATE))
    await server.start()
    try:
        yield server
    finally:
        await server.stop()


class Watcher:
    """A subscriber that reads everything and keeps it; tests wait on what it has seen."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.msgs: list[Message] = []
        self.close_code: int | None = None
        self.closed = False
        self._changed = asyncio.Condition()
        self._task: asyncio.Task[None] | None = None

    async def start(self, timeout: float) -> Watcher:
        ws = await asyncio.wait_for(connect(self.url, compression=None, max_size=None), timeout)
        self._task = asyncio.create_task(self._read(ws))
        await self.wait(lambda: bool(self.msgs), timeout)  # the hello
        return self

    async def _read(self, ws: ClientConnection) -> None:
        try:
            async for data in ws:
                self.msgs.append(from_wire(data))
                await self._notify()
        except ConnectionClosed as exc:
            self.close_code = exc.rcvd.code if exc.rcvd else None
        finally:
            self.closed = True
            self.close_code = self.close_code or ws.close_code
            await ws.close()
            await self._notify()

    async def _notify(self) -> None:
        async with self._changed:
            self._changed.notify_all()

    async def wait(self, pred: Callable[[], bool], timeout: float) -> None:
        async with self._changed:
            await asyncio.wait_for(self._changed.wait_for(pred), timeout)

    def statuses(self, state: str | None = None) -> list[Status]:
        return [m for m in self.msgs if isinstance(m, Status) and (state is None or m.state == state)]

    def poses(self) -> list[Pose]:
        return [m for m in self.msgs if isinstance(m, Pose)]

    @property
    def fps(self) -> int:
        hello = self.msgs[0]
        assert isinstance(hello, Hello)
        return hello.fps

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)


def no_gaps(ps: list[Pose]) -> bool:
    """Consecutive seq, and consecutive frame indices within each stream (a subscriber that joined
    mid-stream starts at some frame; one there from the start at 0)."""
    seq_ok = all(b.seq == a.seq + 1 for a, b in zip(ps, ps[1:], strict=False))
    by_stream: dict[int, list[int]] = {}
    for p in ps:
        by_stream.setdefault(p.stream, []).append(p.frame)
    return seq_ok and all(f == list(range(f[0], f[0] + len(f))) for f in by_stream.values())


def whole(ps: list[Pose], frames: int) -> bool:
    """Every frame of a stream of ``frames`` frames, from frame 0, none missed."""
    return len(ps) == frames and ps[0].frame == 0 and no_gaps(ps)


async def wait_subscribers(server: ChoreoServer, pred: Callable[[int], bool], timeout: float) -> None:
    """Wait until the subscriber count satisfies ``pred`` (the server notifies every change)."""
    cond = server._subs_changed
    async with cond:
        await asyncio.wait_for(cond.wait_for(lambda: pred(server.n_subscribers)), timeout)


async def settle(server: ChoreoServer, timeout: float) -> None:
    """Wait until every connection handler of the server has finished."""
    assert server._server is not None
    while server._server.handler_tasks:
        await asyncio.wait_for(asyncio.gather(*list(server._server.handler_tasks), return_exceptions=True), timeout)


async def closed_code(ws: ClientConnection, timeout: float) -> int | None:
    """Read until the server closes; the close code it sent."""
    try:
        while True:
            await asyncio.wait_for(ws.recv(), timeout)
    except ConnectionClosed as exc:
        return exc.rcvd.code if exc.rcvd else None


def reset(ws_or_writer: Any) -> None:
    """Vanish: a TCP reset (SO_LINGER 0), no close frame, no FIN."""
    transport = ws_or_writer.transport
    sock = transport.get_extra_info("socket")
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    transport.abort()


def upgrade_request(path: str = "/poses?fps=20", pad: int = 0) -> bytes:
    lines = [f"GET {path} HTTP/1.1", "Host: 127.0.0.1", "Upgrade: websocket", "Connection: Upgrade",
             f"Sec-WebSocket-Key: {KEY}", "Sec-WebSocket-Version: 13"]
    lines += [f"X-Pad-{i}: {'p' * 20}" for i in range(pad)]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def audio_block(samples: np.ndarray, seq: int = 0) -> bytes:
    return AudioBlock(np.ascontiguousarray(samples, "<f4").tobytes(), seq=seq).to_wire()


def pack(d: dict[str, Any]) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


# ------------------------------------------------------------------ /poses: junk and oversized messages
async def test_subscriber_junk_is_ignored_and_oversized_messages_close_it_with_1009(server_loaded, server_song,
                                                                                 timeout):
    async with running(server_loaded) as server:
        live = await Watcher(server.url("/poses?fps=20")).start(timeout)
        junk = await Watcher(server.url("/poses?fps=60")).start(timeout)
        async with connect(server.url("/poses?fps=30"), compression=None) as sender:
            for data in (b"\xc1 not msgpack", b"", "text is not msgpack", pack({"type": "ping", "v": 2}),
                         pack({"type": "pose", "v": PROTOCOL_VERSION}), FORMAT, b"\x00" * 4096):
                await sender.send(data)  # up to max_subscriber_message (4096 bytes): read and ignored
            pong = await sender.ping()
            await asyncio.wait_for(pong, timeout)  # the server has read all of it
            await wait_subscribers(server, lambda n: n == 3, timeout)
            server.play(ReplaySource(server_song[: 3 * SR], server.clock))
            await live.wait(lambda: bool(live.statuses("ended")), 3 * timeout)
            await junk.wait(lambda: bool(junk.statuses("ended")), 3 * timeout)
            assert not sender.close_code  # still open: junk within the limit is only ignored
            await sender.send(b"\x00" * 4097)
            assert await closed_code(sender, timeout) == 1009
        async with connect(server.url("/poses?fps=20"), compression=None) as huge:
            await huge.send(b"\x00" * (2 ** 21))  # 2 MiB: refused on its frame header, never buffered
            assert await closed_code(huge, timeout) == 1009
        await wait_subscribers(server, lambda n: n == 2, timeout)
    for w in (live, junk):
        assert whole(w.poses(), 3 * w.fps)


def masked_frame(payload: bytes, opcode: int = 2) -> bytes:
    """One client-to-server WebSocket frame (FIN, masked with a fixed key)."""
    n, mask = len(payload), b"\x01\x02\x03\x04"
    size = bytes([0x80 | n]) if n < 126 else (b"\xfe" + struct.pack(">H", n) if n < 65536
                                              else b"\xff" + struct.pack(">Q", n))
    body = (np.frombuffer(payload, np.uint8) ^ np.resize(np.frombuffer(mask, np.uint8), n)).tobytes()
    return bytes([0x80 | opcode]) + size + mask + body


async def read_close_code(reader: asyncio.StreamReader, timeout: float) -> int | None:
    """Read a server's answer (HTTP response, then unmasked frames) until it closes: its close code, or None
    when the connection ended without a close frame."""
    buf = b""
    while True:
        head, sep, rest = buf.partition(b"\r\n\r\n")
        frames = rest if sep else b""
        while sep and len(frames) >= 2:
            n, at = frames[1] & 0x7F, 2
            if n >= 126:
                at = 4 if n == 126 else 10
                n = int.from_bytes(frames[2: at], "big") if len(frames) >= at else 1 << 62
            if len(frames) < at + n:
                break
            if frames[0] & 0x0F == 8:
                return int.from_bytes(frames[at: at + 2], "big")
            frames = frames[at + n:]
        try:
            chunk = await asyncio.wait_for(reader.read(65536), timeout)
        except ConnectionResetError:
            return None
        if not chunk:
            return None
        buf += chunk


async def test_an_oversized_message_sent_with_the_handshake_is_refused_too(server_loaded, timeout):
    """websockets parses frames pipelined with the request before any hook runs: the subscribers' limit must be
    the server-wide one (it was set in the /poses handler, so such a frame got the 1 MiB ingest limit)."""
    async with running(server_loaded) as server:
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        writer.write(upgrade_request() + masked_frame(b"\x00" * 5000))  # pipelined: before the 101 arrives
        await writer.drain()
        try:
            assert await read_close_code(reader, timeout) in (1009, None)  # refused, on its frame header
        finally:
            writer.close()
            await asyncio.gather(writer.wait_closed(), return_exceptions=True)
        await settle(server, timeout)
        assert server.n_subscribers == 0


# ------------------------------------------------------------------ /ingest: junk, unknown types, oversized
BEFORE_HEADER: dict[str, tuple[list[bytes | str], int]] = {  # refused before a stream begins: message(s) -> close code
    "not msgpack": ([b"\xc1\xc1 junk"], 1002),
    "a text message": (['{"type": "format", "v": 2}'], 1002),
    "an unknown type": ([pack({"type": "ping", "v": PROTOCOL_VERSION})], 1002),
    "audio before the header": ([audio_block(np.zeros(2400))], 1002),
    "end before the header": ([AudioEnd("x").to_wire()], 1002),
    "a header of protocol version 1": ([pack({**msgpack.unpackb(FORMAT), "v": 1})], 1002),
    "an unsupported sample rate": ([AudioFormat(sample_rate=4_000).to_wire()], 1002),
    "an infinite length": ([pack({**msgpack.unpackb(FORMAT), "duration_s": float("inf")})], 1002),
    "a header of wrong types": ([pack({**msgpack.unpackb(FORMAT), "channels": "2"})], 1002),
    "an oversized message": ([b"\x00" * (2 ** 20 + 1)], 1009),
}
AFTER_HEADER: dict[str, tuple[bytes | str, int]] = {  # after a header and 1 s of audio: closed, the stream lost
    "not msgpack": (b"\xc1\xc1 junk", 1002),
    "a text message": ("hello", 1002),
    "an unknown type": (pack({"type": "ping", "v": PROTOCOL_VERSION}), 1002),
    "a pose (wrong direction)": (Pose(seq=0, t=0.0, sent=0.0, positions=np.zeros((21, 3))).to_wire(), 1002),
    "a second header": (FORMAT, 1002),
    "a partial frame": (AudioBlock(b"\x00" * 6).to_wire(), 1002),
    "audio of another version": (pack({"type": "audio", "v": 1, "data": b""}), 1002),
    "an oversized block": (audio_block(np.zeros(2 ** 18 + 1)), 1009),  # just over 1 MiB
}


async def test_ingest_junk_closes_the_publisher_and_ends_the_stream_as_lost(server_loaded, server_song, timeout):
    async with running(server_loaded, ingest=True) as server:
        watcher = await Watcher(server.url("/poses?fps=20")).start(timeout)
        for case, (msgs, code) in BEFORE_HEADER.items():
            async with connect(server.url("/ingest"), compression=None) as ws:
                for m in msgs:
                    await ws.send(m)
                assert await closed_code(ws, timeout) == code, case
        assert server.default.pipeline.streams_started == 0 and not watcher.statuses()
        for i, (case, (junk, code)) in enumerate(AFTER_HEADER.items()):
            async with connect(server.url("/ingest"), compression=None) as ws:
                await ws.send(FORMAT)
                started = from_wire(await asyncio.wait_for(ws.recv(), timeout))
                assert isinstance(started, Status) and started.state == "started", case
                await ws.send(audio_block(server_song[:SR]))
                await ws.send(junk)
                assert await closed_code(ws, timeout) == code, case
            await watcher.wait(lambda n=i + 1: len(watcher.statuses("lost")) == n, 3 * timeout)  # type: ignore[misc]
            lost = watcher.statuses("lost")[-1]
            assert lost.stream == started.stream and lost.duration_s == 1.0, case  # the audio before the junk
        sink = WebSocketSink(server.url("/ingest"))  # and a good publisher is served as ever
        await sink.begin("test", SR, 1)
        await sink.feed(server_song[: 2 * SR])
        await sink.end()
        await watcher.wait(lambda: bool(watcher.statuses("ended")), 3 * timeout)
        stayed = not watcher.closed
    assert [s.state for s in watcher.statuses()] == ["started", "lost"] * len(AFTER_HEADER) + ["started", "ended"]
    assert stayed and no_gaps(watcher.poses())
    assert watcher.statuses("ended")[0].duration_s == 2.0


# ------------------------------------------------------------------ clients that never read
async def test_clients_that_never_read_are_closed_1008_and_the_others_miss_nothing(server_loaded, server_song,
                                                                                  timeout):
    # The stall is a quarter of a timeout unit (2.5 s, scaled with CHOREO_TEST_TIMEOUT_SCALE): far beyond any
    # pause a busy machine gives a client that reads. The song loops until all four are gone, so the song's
    # end never races the stall decision; the test waits for the server's decisions, not for a time.
    async with running(server_loaded, stall_s=timeout / 4, sndbuf=8192, queue_frames=4096,
                       close_timeout_s=3 * timeout) as server:
        stalled = []
        for fps in (20, 30, 60, 60):
            sock = socket.socket()
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a small TCP window, and then no reading
            sock.connect(("127.0.0.1", server.port))
            stalled.append(await connect(server.url(f"/poses?fps={fps}"), sock=sock, max_queue=1, compression=None))
        await wait_subscribers(server, lambda n: n == 4, timeout)
        closes, changed = closes_observed([s for g in server.default.groups.values() for s in g.subs])
        live = [await Watcher(server.url(f"/poses?fps={f}")).start(timeout) for f in (20, 60)]
        await wait_subscribers(server, lambda n: n == 6, timeout)
        server.play(ReplaySource(server_song, server.clock, loop=True))
        while len(closes) < 4:
            changed.clear()
            await asyncio.wait_for(changed.wait(), 3 * timeout)
        codes = [await closed_code(ws, timeout) for ws in stalled]  # what they had buffered, then the close
        await wait_subscribers(server, lambda n: n == 2, timeout)
        for w in live:  # and the live ones go on: a few more frames after the last stall
            n = len(w.poses())
            await w.wait(lambda w=w, n=n: len(w.poses()) >= n + w.fps, 3 * timeout)  # type: ignore[misc]
        health = server.health()
        stayed = [not w.closed for w in live]
        for w in live:
            await w.stop()
    assert stayed == [True, True]
    assert closes == [1008] * 4 and codes == [1008] * 4 and health["subscribers_closed_stalled"] == 4
    for w in live:
        ps = w.poses()
        assert ps[0].frame == 0 and no_gaps(ps)  # every frame from the first, none missed


# ------------------------------------------------------------------ connect/disconnect churn
def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


async def _churn_one(port: int, url: str, kind: str, timeout: float) -> None:
    if kind in ("clean", "no-read", "abort"):
        # max_queue=None: a websockets client whose queue is full stops reading, and its close() then waits its
        # whole close timeout for the server's close frame, queued behind the frames it no longer reads
        ws = await asyncio.wait_for(connect(url, compression=None, max_size=None, max_queue=None), timeout)
        if kind != "no-read":
            await asyncio.wait_for(ws.recv(), timeout)  # the hello
        if kind == "abort":
            reset(ws)
        await ws.close()
        return
    reader, writer = await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port), timeout)
    req = upgrade_request()
    writer.write(req[: len(req) // 2] if kind == "half" else req)  # "half": closed mid-handshake
    await writer.drain()
    if kind == "rst":
        reset(writer)  # the whole request, then a reset before reading the answer
    else:
        writer.close()
    await asyncio.gather(writer.wait_closed(), return_exceptions=True)


async def test_two_thousand_connections_come_and_go_and_leave_nothing_behind(server_loaded, server_song, timeout):
    rng = random.Random(0)
    async with running(server_loaded) as server:
        fds = open_fds()
        # frames fan out during the churn; the music at twice real time (an engine flat out, as on the fast
        # test clock, holds the GIL so much that each handshake takes ~100x longer)
        server.play(ReplaySource(server_song, Clock(2.0), loop=True))
        urls = [server.url(f"/poses?fps={f}") for f in (20, 30, 60)]
        for i in range(500):  # one after another
            await _churn_one(server.port, urls[i % 3], "clean", timeout)
        kinds = ("clean", "no-read", "abort", "half", "rst")
        for _ in range(10):  # and 150 at a time
            wave = [_churn_one(server.port, rng.choice(urls), rng.choice(kinds), timeout) for _ in range(150)]
            await asyncio.wait_for(asyncio.gather(*wave), 6 * timeout)
        await settle(server, 3 * timeout)
        assert server.n_subscribers == 0 and server.health()["subscribers"] == 0
        assert open_fds() <= fds + 4  # every socket was closed, on both sides
        fresh = await Watcher(urls[2]).start(timeout)
        await fresh.wait(lambda: len(fresh.poses()) >= 60, 3 * timeout)
        assert no_gaps(fresh.poses())
        await fresh.stop()


def listen_overflows() -> int:
    """The kernel's count of connections dropped because a listen queue was full (TcpExt ListenOverflows)."""
    path = "/proc/net/netstat"
    if not os.path.exists(path):
        pytest.skip("no /proc/net/netstat on this system")
    lines = [line.split() for line in open(path).read().splitlines() if line.startswith("TcpExt:")]
    return int(dict(zip(lines[0], lines[1], strict=True))["ListenOverflows"])


async def test_a_burst_of_500_connects_overflows_no_listen_queue(server_loaded, timeout):
    """asyncio's default listen backlog (100) dropped SYNs of a burst (each costing its client a 1 s retry)."""
    async with running(server_loaded) as server:
        before = listen_overflows()
        burst = [_churn_one(server.port, server.url("/poses"), "half", timeout) for _ in range(500)]
        await asyncio.wait_for(asyncio.gather(*burst), 6 * timeout)
        assert listen_overflows() == before


# ------------------------------------------------------------------ the subscriber limit
async def test_subscribers_beyond_the_limit_get_503_and_the_others_are_unaffected(server_loaded, server_song,
                                                                                timeout):
    async with running(server_loaded, max_subscribers=4) as server:
        subs = [await Watcher(server.url(f"/poses?fps={f}")).start(timeout) for f in (20, 30, 60, 20)]
        for _ in range(3):
            with pytest.raises(InvalidStatus) as refused:
                await asyncio.wait_for(connect(server.url("/poses?fps=20"), compression=None), timeout)
            assert refused.value.response.status_code == 503
            assert refused.value.response.body == b"too many subscribers\n"
            assert refused.value.response.headers["Retry-After"] == "5"
        server.play(ReplaySource(server_song[: 4 * SR], server.clock))
        for w in subs:
            await w.wait(lambda w=w: bool(w.statuses("ended")), 3 * timeout)  # type: ignore[misc]
        await subs[0].stop()  # one leaves: there is room again
        await wait_subscribers(server, lambda n: n == 3, timeout)
        again = await Watcher(server.url("/poses?fps=20")).start(timeout)
        assert server.n_subscribers == 4 and server.health()["refused"]["busy"] == 3
        await again.stop()
    for w in subs:
        assert whole(w.poses(), 4 * w.fps)


# ------------------------------------------------------------------ a publisher that vanishes
async def test_a_publisher_that_vanishes_mid_stream_and_comes_back(server_loaded, server_song, timeout):
    async with running(server_loaded, ingest=True) as server:
        watcher = await Watcher(server.url("/poses?fps=30")).start(timeout)
        ids = []
        for attempt in range(2):
            ws = await connect(server.url("/ingest"), compression=None)
            await ws.send(FORMAT)
            started = from_wire(await asyncio.wait_for(ws.recv(), timeout))
            assert isinstance(started, Status) and started.state == "started"
            ids.append(started.stream)
            for k in range(4):
                await ws.send(audio_block(server_song[k * SR // 2: (k + 1) * SR // 2], seq=k))
            await asyncio.wait_for(await ws.ping(), timeout)  # the server has read the audio
            reset(ws)  # gone without a word
            await watcher.wait(lambda n=attempt + 1: len(watcher.statuses("lost")) == n, 3 * timeout)  # type: ignore[misc]
        sink = WebSocketSink(server.url("/ingest"))  # back for good
        ids.append(await sink.begin("test", SR, 1))
        await sink.feed(server_song[:SR])
        await sink.end()
        await watcher.wait(lambda: bool(watcher.statuses("ended")), 3 * timeout)
        stayed = not watcher.closed
    st = watcher.statuses()
    assert [s.state for s in st] == ["started", "lost", "started", "lost", "started", "ended"]
    assert [s.stream for s in st] == [ids[0], ids[0], ids[1], ids[1], ids[2], ids[2]] and ids == sorted(set(ids))
    assert [s.duration_s for s in st if s.state != "started"] == [2.0, 2.0, 1.0]
    assert stayed and no_gaps(watcher.poses())  # the subscriber stayed connected, and missed nothing


async def test_a_publisher_that_vanishes_while_the_engine_is_busy_still_ends_its_stream(server_loaded, timeout):
    """The engine thread is held, so the next stream's begin waits on the full hop queue while its publisher
    resets; when the engine is free, that stream must still end (as lost), not stay open forever (the gate sent
    'started' outside the try that ends the stream, so it did)."""
    async with running(server_loaded, ingest=True, hop_queue=2) as server:
        watcher = await Watcher(server.url("/poses?fps=20")).start(timeout)
        hold = threading.Event()
        held = asyncio.create_task(server.default.worker.run(hold.wait))
        try:
            first = WebSocketSink(server.url("/ingest"))
            await first.begin("first", SR, 1)
            await first.end()  # its last hop and end fill the hop queue
            second = await connect(server.url("/ingest"), compression=None)
            await second.send(FORMAT)
            await asyncio.wait_for(await second.ping(), timeout)  # the server has the header (begin waits)
            reset(second)
            assert server.default.gate is not None and server.default.gate.publisher is not None
            await asyncio.wait_for(server.default.gate.publisher.wait_closed(), timeout)  # the server saw the reset
        finally:
            hold.set()
            await held
        await watcher.wait(lambda: len(watcher.statuses("started")) == 2, 3 * timeout)
        await watcher.wait(lambda: len(watcher.statuses("lost")) == 1, timeout)
        await watcher.stop()
        await settle(server, timeout)
        assert server.default.pipeline.current is None and server.health()["state"] == "waiting"
    assert [s.state for s in watcher.statuses()] == ["started", "ended", "started", "lost"]


# ------------------------------------------------------------------ slow-loris and malformed HTTP
async def _trickle(port: int, request: bytes, pace: float) -> tuple[int, bytes]:
    """Send ``request`` a byte at a time, waiting up to ``pace`` for the server after each byte; returns how
    many bytes went out before the server answered or cut us off, and its answer (b"": closed)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    sent = 0
    try:
        for i in range(len(request)):
            writer.write(request[i: i + 1])
            await writer.drain()
            sent += 1
            try:
                return sent, await asyncio.wait_for(reader.read(4096), pace)
            except TimeoutError:
                continue
        return sent, b"<request complete>"
    except (ConnectionResetError, BrokenPipeError):
        return sent, b""
    finally:
        writer.close()
        await asyncio.gather(writer.wait_closed(), return_exceptions=True)


async def _idle(port: int, timeout: float) -> bytes:
    """Connect and send nothing; what the server sends before it closes (b"": nothing)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        return await asyncio.wait_for(reader.read(), timeout)
    except ConnectionResetError:
        return b""
    finally:
        writer.close()
        await asyncio.gather(writer.wait_closed(), return_exceptions=True)


async def test_slow_loris_is_cut_after_the_open_timeout_while_others_are_served(server_loaded, server_song,
                                                                              timeout):
    open_timeout = timeout / 10
    request = upgrade_request(pad=30)  # ~900 bytes: at one byte per open_timeout / 10, ~90 open timeouts
    async with running(server_loaded, open_timeout_s=open_timeout) as server:
        server.play(ReplaySource(server_song, server.clock, loop=True))
        lorises = [asyncio.create_task(_trickle(server.port, request, open_timeout / 10)) for _ in range(20)]
        idle = [asyncio.create_task(_idle(server.port, 3 * timeout)) for _ in range(5)]
        watcher = await Watcher(server.url("/poses?fps=60")).start(timeout)  # served meanwhile
        await watcher.wait(lambda: len(watcher.poses()) >= 120, 3 * timeout)
        results = await asyncio.wait_for(asyncio.gather(*lorises), 6 * timeout)
        answers = await asyncio.wait_for(asyncio.gather(*idle), 6 * timeout)
        await watcher.stop()
        await settle(server, timeout)
        assert server.n_subscribers == 0
    assert all(sent < len(request) and not got.startswith(b"HTTP/1.1 101") for sent, got in results), results
    assert answers == [b""] * 5
    assert no_gaps(watcher.poses())


MALFORMED = [
    b"GARBAGE\r\n\r\n",
    b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03" + bytes(range(32)) + b"\r\n\r\n",  # a TLS client hello
    b"GET /poses HTTP/1.1\r\nHost: x\r\nX-Long: " + b"a" * 100_000 + b"\r\n\r\n",
    b"GET /poses HTTP/1.1\r\n" + b"".join(b"X-%d: y\r\n" % i for i in range(500)) + b"\r\n",
    upgrade_request().replace(KEY.encode(), b"not-a-key"),
    upgrade_request().replace(b"Version: 13", b"Version: 7"),
    upgrade_request("/poses?fps=abc"),
    upgrade_request("/poses/../../etc/passwd"),
    upgrade_request("/ingest"),  # no ingest on this server
    b"POST /poses HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\n\r\nhello",
    b"GET /poses HTTP/1.0\r\n\r\n",
    b"\x00" * 64 + b"\r\n\r\n",
]


@pytest.mark.parametrize("request_bytes", MALFORMED, ids=range(len(MALFORMED)))
async def test_malformed_http_is_refused_and_the_server_keeps_serving(server_loaded, request_bytes, timeout):
    async with running(server_loaded) as server:
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        writer.write(request_bytes)
        try:
            await writer.drain()
            answer = await asyncio.wait_for(reader.read(), timeout)
        except (ConnectionResetError, BrokenPipeError):
            answer = b""
        writer.close()
        await asyncio.gather(writer.wait_closed(), return_exceptions=True)
        assert answer == b"" or answer.startswith((b"HTTP/1.1 4", b"HTTP/1.1 5")), answer[:200]
        watcher = await Watcher(server.url("/poses?fps=20")).start(timeout)
        await watcher.stop()
        await settle(server, timeout)
        assert server.n_subscribers == 0
