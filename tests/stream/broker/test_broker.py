"""Broker mode on the real NATS broker: engines publish, `choreograph relay` processes fan out; relay death,
engine restart and broker restart; late-join hellos; rooms isolated.

Needs nats-server with JetStream at 127.0.0.1:4222 (``CHOREO_TEST_BROKER`` to use another); the broker
restart test starts its own private nats-server (``/usr/sbin/nats-server``, or ``CHOREO_NATS_SERVER``) on a
free port, so the system broker is never disturbed. Every test uses its own subject namespace.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import SERVER_SONG, TIMEOUT
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from clients.subscribe import Frame, Subscription
from engine.errors import ConfigError
from engine.wire import Hello, Pose, Status, WireError, from_wire
from stream.broker.link import BrokerLink, attach_broker, connect_broker, hello_store
from stream.broker.relay import Relay
from stream.broker.subjects import BrokerAddress, HelloRecord, frames_filter, message_kind, pose_sent
from stream.net.config import RelayConfig
from stream.net.fanout import Group

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[3]
BROKER = os.environ.get("CHOREO_TEST_BROKER", "nats://127.0.0.1:4222")
NATS_SERVER = os.environ.get("CHOREO_NATS_SERVER") or shutil.which("nats-server") or "/usr/sbin/nats-server"
OTHER_SONG = "Kevin_MacLeod_-_P_I_Tchaikovsky_Dance_of_the_Sugar_Plum_Fairy.hq.ogg"
REQUIRE_BROKER = os.environ.get("CHOREO_REQUIRE_BROKER", "") not in ("", "0")
HOW_TO_START = ("start one with JetStream: `nats-server -a 127.0.0.1 -p 4222 -js -sd /var/lib/nats-server` "
                "(Debian: apt-get install nats-server; .ci/run starts it), or set CHOREO_TEST_BROKER=nats://HOST:PORT")


def _namespace(tag: str) -> str:
    return f"t{os.getpid()}-{tag}"


def _broker_url(ns: str, base: str = BROKER) -> str:
    return f"{base}?namespace={ns}"


@pytest.fixture(scope="module")
def broker() -> str:
    """The system broker's address. Not reachable: the tests skip, saying how to start one (or fail, where
    ``CHOREO_REQUIRE_BROKER=1`` says a broker must be there, as `.ci/run` does after starting one)."""
    addr = BrokerAddress.parse(BROKER)
    host, _, port = addr.servers[0].split("://", 1)[1].rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=TIMEOUT / 5).close()
    except OSError as exc:
        why = f"no NATS broker at {BROKER} ({exc}); these tests need the real one: {HOW_TO_START}"
        if REQUIRE_BROKER:
            pytest.fail(f"{why} (CHOREO_REQUIRE_BROKER is set)", pytrace=False)
        pytest.skip(why)
    return BROKER


async def _drop_bucket(url: str) -> None:
    nc = await connect_broker(BrokerAddress.parse(url), "choreograph-test-cleanup")
    try:
        await nc.jetstream().delete_key_value(f"{BrokerAddress.parse(url).namespace}-hello")
    except Exception:  # already gone
        pass
    await nc.close()


# ---------------------------------------------------------------------------------------------- processes
class Child:
    """A ``choreograph`` subprocess; a thread reads its stdout so that every wait has a deadline."""

    def __init__(self, args: list[str], log_path: Path) -> None:
        self.log_path = log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 (closed in stop/kill)
        self.proc = subprocess.Popen([sys.executable, "-m", "stream.cli", *args], cwd=REPO, text=True,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"), stdout=subprocess.PIPE,
                                     stderr=self._log)
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def stderr_tail(self) -> str:
        return self.log_path.read_text(errors="replace")[-2000:]

    def line(self, prefix: str, timeout: float) -> str:
        """The first stdout line that starts (after spaces) with ``prefix``, waiting up to ``timeout``."""
        deadline = time.monotonic() + timeout
        while True:
            for seen in self.seen:
                if seen.strip().startswith(prefix):
                    return seen.strip()
            try:
                got = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no {prefix!r} line within {timeout:g} s; stderr: {self.stderr_tail()}") from None
            if got is None:
                raise AssertionError(f"exited ({self.proc.wait()}) before a {prefix!r} line: {self.stderr_tail()}")
            self.seen.append(got)

    def ready(self, timeout: float) -> Child:
        self.line("Ctrl-C stops.", timeout)
        return self

    def poses(self, room: str | None = None, fps: int = 20) -> str:
        """ws://HOST:PORT/poses[/ROOM]?fps=N of this engine or relay."""
        base = self.line("poses", 0).split()[1].split("/poses")[0]
        return f"{base}/poses{'/' + room if room else ''}?fps={fps}"

    def http(self, path: str) -> str:
        return self.poses().split("/poses")[0].replace("ws://", "http://") + path

    def stop(self, timeout: float) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self._log.close()
        return self.proc.wait()

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()


def engine(tmp: Path, url: str, models: Path, music: Path, name: str, rooms: bool = False) -> Child:
    args = ["serve", "--replay", str(music / SERVER_SONG), "--loop", "--port", "0", "--models", str(models),
            "--k", "64", "--broker", url]
    if rooms:
        args += ["--room", f"b=replay:{music / OTHER_SONG}"]
    return Child(args, tmp / f"{name}.log")


def relay(tmp: Path, url: str, name: str) -> Child:
    return Child(["relay", "--broker", url, "--port", "0", "--linger", "0"], tmp / f"{name}.log")


def get_text(url: str) -> str:
    with urllib.request.urlopen(url, timeout=TIMEOUT) as r:
        return str(r.read().decode())


def get_json(url: str) -> dict[str, Any]:
    return dict(json.loads(get_text(url)))


@dataclass
class Record:
    """What one raw viewer got: the hello's bytes, then every pose's seq and bytes in arrival order."""

    url: str
    hello: bytes = b""
    seqs: list[int] = field(default_factory=list)
    frames: dict[int, bytes] = field(default_factory=dict)
    statuses: list[Status] = field(default_factory=list)


async def record(rec: Record, enough: Callable[[], bool], changed: asyncio.Event) -> Record:
    async with connect(rec.url, compression=None, max_size=2 ** 22) as ws:
        rec.hello = bytes(await ws.recv())  # type: ignore[arg-type]
        async for data in ws:
            assert isinstance(data, bytes)
            kind = message_kind(data)
            if kind == "pose":
                p = from_wire(data)
                rec.seqs.append(p.seq)
                rec.frames[p.seq] = data
            elif kind == "status":
                rec.statuses.append(from_wire(data))
            changed.set()
            if enough():
                return rec
    return rec


async def record_all(urls: list[str], enough: Callable[[list[Record]], bool], timeout: float) -> list[Record]:
    recs = [Record(u) for u in urls]
    changed = asyncio.Event()
    tasks = [asyncio.create_task(record(r, lambda: enough(recs), changed)) for r in recs]
    try:
        async with asyncio.timeout(timeout):
            await asyncio.gather(*tasks)
    finally:
        for t in tasks:
            t.cancel()
    return recs


def common(recs: list[Record]) -> set[int]:
    return set.intersection(*(set(r.frames) for r in recs))


# ---------------------------------------------------------------------------------------------- a cluster
@dataclass
class Cluster:
    url: str
    engine: Child
    a: Child
    b: Child


@pytest.fixture(scope="module")
def cluster(broker: str, trained_models_dir: Path, music_dir: Path, tmp_path_factory: pytest.TempPathFactory
            ) -> Iterator[Cluster]:
    """One engine process with two rooms (default and b, two songs) and two relay processes, on the system broker."""
    tmp = tmp_path_factory.mktemp("cluster")
    url = _broker_url(_namespace("cluster"), broker)
    eng = engine(tmp, url, trained_models_dir, music_dir, "engine", rooms=True)
    children = [eng]
    try:
        eng.ready(6 * TIMEOUT)
        children += [relay(tmp, url, "relay-a"), relay(tmp, url, "relay-b")]
        for c in children[1:]:
            c.ready(3 * TIMEOUT)
        yield Cluster(url, eng, children[1], children[2])
    finally:
        for c in reversed(children):
            c.stop(2 * TIMEOUT)
        asyncio.run(_drop_bucket(url))


async def test_viewers_on_two_relays_get_the_engines_frames_byte_for_byte(cluster: Cluster, timeout: float):
    urls = [cluster.engine.poses(fps=30), cluster.a.poses(fps=30), cluster.b.poses(fps=30)]
    recs = await record_all(urls, lambda rs: len(common(rs)) >= 30, 3 * timeout)
    direct, via_a, via_b = recs
    assert via_a.hello == via_b.hello == direct.hello  # the engine's hello, unchanged, from both relays
    assert isinstance(from_wire(via_a.hello), Hello) and from_wire(via_a.hello).fps == 30
    for seq in common(recs):
        assert via_a.frames[seq] == via_b.frames[seq] == direct.frames[seq]  # the same bytes, not re-encoded
    for r in recs:
        assert r.seqs == sorted(r.seqs) and len(set(r.seqs)) == len(r.seqs)  # in order, never twice
    for relay_child in (cluster.a, cluster.b):
        h = await asyncio.to_thread(get_json, relay_child.http("/healthz"))
        assert h["broker"]["connected"] and h["frames_sent"] >= 30 and h["broker_latency_ms"]["p50_ms"] is not None
        metrics = await asyncio.to_thread(get_text, relay_child.http("/metrics"))
        assert "choreograph_relay_broker_latency_seconds" in metrics


async def test_a_late_viewer_gets_the_rooms_current_hello(cluster: Cluster, timeout: float):
    direct = Record(cluster.engine.poses(fps=60))
    first_pose = asyncio.Event()
    await asyncio.wait_for(record(direct, lambda: bool(direct.seqs), first_pose), timeout)  # the stream is on
    stream_id = from_wire(direct.frames[direct.seqs[0]]).stream
    late = Record(cluster.b.poses(fps=60))  # nobody watched 60 fps on relay b: its hello comes from the KV store
    await asyncio.wait_for(record(late, lambda: bool(late.seqs), asyncio.Event()), timeout)
    hello = from_wire(late.hello)
    assert isinstance(hello, Hello)
    assert late.hello == direct.hello  # the very hello the engine gives now
    assert hello.fps == 60 and hello.state == "streaming" and hello.stream == stream_id and hello.epoch_t0 > 0
    assert from_wire(late.frames[late.seqs[0]]).stream == stream_id
    again = Record(cluster.b.poses(fps=60))  # a second late viewer: the relay's cached copy, the same bytes
    await asyncio.wait_for(record(again, lambda: True, asyncio.Event()), timeout)
    assert again.hello == late.hello


async def test_two_rooms_are_isolated_from_each_other(cluster: Cluster, timeout: float):
    urls = [cluster.a.poses("b", 20), cluster.engine.poses("b", 20), cluster.a.poses(None, 20)]

    def enough(rs: list[Record]) -> bool:
        return len(common(rs[:2])) >= 20 and len(rs[2].seqs) >= 20

    relay_b, direct_b, relay_default = await record_all(urls, enough, 3 * timeout)
    assert relay_b.hello == direct_b.hello and from_wire(relay_b.hello).audio == "/audio/b"
    assert from_wire(relay_default.hello).audio == "/audio"
    for seq in common([relay_b, direct_b]):
        assert relay_b.frames[seq] == direct_b.frames[seq]
    b_frames = set(relay_b.frames.values())
    assert not b_frames & set(relay_default.frames.values())  # no frame of one room reached the other
    with pytest.raises(InvalidStatus) as missing:
        await connect(cluster.a.poses("no-such-room", 20), open_timeout=timeout)
    assert missing.value.response.status_code == 404


async def test_a_killed_relays_viewers_move_to_the_other_and_go_on_at_the_current_music_time(
        cluster: Cluster, tmp_path: Path, timeout: float):
    doomed = relay(tmp_path, cluster.url, "relay-doomed")
    await asyncio.to_thread(doomed.ready, 3 * timeout)
    sub = Subscription([doomed.poses(fps=30), cluster.a.poses(fps=30)], 30, backoff_s=(0.05, 0.5), retries=20)
    frames: list[Frame] = []

    async def watch() -> None:
        async for f in sub:
            frames.append(f)
            if sum(1 for x in frames if x.url == sub.urls[0]) == 15 and doomed.proc.poll() is None:
                doomed.kill()  # mid-stream, no goodbye: SIGKILL
            if sum(1 for x in frames if x.url == sub.urls[1]) >= 15:
                return

    try:
        await asyncio.wait_for(watch(), 4 * timeout)
    finally:
        sub.close()
        doomed.stop(timeout)
    before = [f for f in frames if f.url == sub.urls[0]]
    after = [f for f in frames if f.url == sub.urls[1]]
    assert len(before) >= 15 and len(after) >= 15 and frames == before + after  # (>: what the socket held)
    assert sub.connections == 2
    assert after[0].stream == before[-1].stream and after[0].seq > before[-1].seq  # the same stream, later on
    assert after[0].t > before[-1].t  # the current music time, not the stream's start
    ts = [f.t for f in frames]
    assert ts == sorted(ts)


async def test_an_engine_restart_is_picked_up_by_the_running_relay(broker: str, trained_models_dir: Path,
                                                                   music_dir: Path, tmp_path: Path, timeout: float):
    url = _broker_url(_namespace("restart"), broker)
    first = engine(tmp_path, url, trained_models_dir, music_dir, "engine-1")
    children = [first]
    sub: Subscription | None = None
    try:
        await asyncio.to_thread(first.ready, 6 * timeout)
        edge = relay(tmp_path, url, "relay")
        children.append(edge)
        await asyncio.to_thread(edge.ready, 3 * timeout)
        sub = Subscription(edge.poses(fps=20), 20, backoff_s=(0.05, 0.5), retries=40)
        frames: list[tuple[int, Frame]] = []
        hellos: list[Hello] = []
        restarted = asyncio.Event()

        async def watch() -> None:
            assert sub is not None
            async for f in sub:
                if not hellos or hellos[-1] is not f.hello:
                    hellos.append(f.hello)
                frames.append((sub.connections, f))
                if len(frames) == 10:
                    first.kill()
                    restarted.set()
                if sub.connections >= 2 and sum(1 for c, _ in frames if c == 2) >= 10:
                    return

        task = asyncio.create_task(watch())
        await asyncio.wait_for(restarted.wait(), 2 * timeout)
        second = engine(tmp_path, url, trained_models_dir, music_dir, "engine-2")
        children.append(second)
        await asyncio.to_thread(second.ready, 6 * timeout)
        await asyncio.wait_for(task, 3 * timeout)
        h = await asyncio.to_thread(get_json, edge.http("/healthz"))
    finally:
        if sub is not None:
            sub.close()
        for c in reversed(children):
            c.stop(2 * timeout)
        await _drop_bucket(url)
    assert edge.proc.returncode == 0  # the relay ran through and stopped cleanly at the end
    assert h["engine_restarts"] == 1
    assert len(hellos) == 2 and hellos[1].epoch_t0 > hellos[0].epoch_t0  # the new engine's hello
    for conn in (1, 2):
        seqs = [f.seq for c, f in frames if c == conn]
        assert seqs and seqs == sorted(seqs)
    assert frames[-1][1].hello is hellos[1]


# ---------------------------------------------------------------------------------------------- broker restart
class PrivateBroker:
    """A nats-server of this test's own (JetStream in a temp folder) on a free port: killed and restarted at will."""

    def __init__(self, store: Path) -> None:
        if not Path(NATS_SERVER).exists():
            why = f"nats-server not found at {NATS_SERVER} (set CHOREO_NATS_SERVER); {HOW_TO_START}"
            if REQUIRE_BROKER:
                pytest.fail(f"{why} (CHOREO_REQUIRE_BROKER is set)", pytrace=False)
            pytest.skip(why)
        self.store = store
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.url = f"nats://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[str] | None = None

    def start(self, timeout: float) -> None:
        self.proc = subprocess.Popen([NATS_SERVER, "-a", "127.0.0.1", "-p", str(self.port), "-js", "-sd",
                                      str(self.store)], stderr=subprocess.PIPE, text=True)
        assert self.proc.stderr is not None
        lines: queue.Queue[str | None] = queue.Queue()

        def read(stream: Any) -> None:
            for line in stream:
                lines.put(line)
            lines.put(None)

        threading.Thread(target=read, args=(self.proc.stderr,), daemon=True).start()
        deadline = time.monotonic() + timeout
        while True:
            line = lines.get(timeout=max(0.01, deadline - time.monotonic()))
            assert line is not None, "the private nats-server exited at start"
            if "Server is ready" in line:
                return

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


async def test_engine_and_relay_ride_out_a_broker_restart(trained_models_dir: Path, music_dir: Path,
                                                          tmp_path: Path, timeout: float):
    nats = PrivateBroker(tmp_path / "jetstream")
    nats.start(timeout)
    url = _broker_url("restart", nats.url)
    children: list[Child] = []
    sub: Subscription | None = None
    try:
        eng = engine(tmp_path, url, trained_models_dir, music_dir, "engine")
        children.append(eng)
        await asyncio.to_thread(eng.ready, 6 * timeout)
        edge = relay(tmp_path, url, "relay")
        children.append(edge)
        await asyncio.to_thread(edge.ready, 3 * timeout)
        sub = Subscription(edge.poses(fps=20), 20, backoff_s=(0.05, 0.5), retries=40)
        frames: list[Frame] = []
        mark: list[int] = []

        async def watch() -> None:
            assert sub is not None
            async for f in sub:
                frames.append(f)
                if len(frames) == 10:
                    nats.kill()  # SIGKILL: the broker is gone for both sides
                    await asyncio.to_thread(nats.start, timeout)  # back on the same port and store
                    mark.append(len(frames))
                if mark and len(frames) >= mark[0] + 10:
                    return

        await asyncio.wait_for(watch(), 4 * timeout)
        late = Record(edge.poses(fps=60))  # a viewer of a feed the relay never had: its hello is still there
        await asyncio.wait_for(record(late, lambda: bool(late.seqs), asyncio.Event()), 2 * timeout)
        h = await asyncio.to_thread(get_json, edge.http("/healthz"))
    finally:
        if sub is not None:
            sub.close()
        for c in reversed(children):
            c.stop(2 * timeout)
        nats.kill()
    assert sub.connections == 1  # the viewer's connection to the relay lasted through the outage
    seqs = [f.seq for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # frames were lost in the gap, none reordered
    assert h["broker"]["connected"] and h["broker"]["reconnects"] >= 1
    assert isinstance(from_wire(late.hello), Hello) and from_wire(late.hello).fps == 60


async def test_the_engine_makes_the_hello_bucket_again_on_a_broker_that_lost_its_storage(tmp_path: Path,
                                                                                      timeout: float):
    """A broker back with empty storage has no hello bucket: the engine's next hello put fails and it makes the
    bucket again (before, nats-py 2.17's error for it went unrecognised, and every new relay feed got 404)."""
    nats = PrivateBroker(tmp_path / "before")
    nats.start(timeout)
    addr = BrokerAddress.parse(_broker_url("lost", nats.url))
    nc = await connect_broker(addr, "engine")
    kv = await hello_store(nc.jetstream(), addr, create=True)
    assert kv is not None
    link = BrokerLink(FakeServer("default"), nc, kv, addr, refresh_s=0.2)
    await link.start()
    probe = None
    try:
        nats.kill()
        nats.store = tmp_path / "after"  # back on its port with nothing stored
        nats.start(timeout)
        probe = await connect_broker(addr, "probe")

        async def stored() -> None:
            while True:  # the engine refreshes its hellos every 0.2 s here
                store = await hello_store(probe.jetstream(), addr, create=False)
                if store is not None:
                    with contextlib.suppress(Exception):
                        if await store.get("default.20"):
                            return
                await asyncio.sleep(0.05)

        await asyncio.wait_for(stored(), 6 * timeout)
        assert link.health()["kv_errors"] >= 1
    finally:
        if probe is not None:
            await probe.close()
        await link.close()
        nats.kill()


async def test_a_rooms_setting_change_reaches_the_relays_hello_at_once(broker: str, timeout: float):
    """A style or mode change (the server tells its setting_listeners) re-sends the room's hellos now: with a
    refresh of an hour, only the change can have put them again."""
    addr = BrokerAddress.parse(_broker_url("setting"))
    server = FakeServer("default")
    nc = await connect_broker(addr, "engine")
    kv = await hello_store(nc.jetstream(), addr, create=True)
    assert kv is not None
    link = BrokerLink(server, nc, kv, addr, refresh_s=3600.0)
    await link.start()
    try:
        puts = link.stats.kv_puts
        room = server.rooms["default"]
        room.stream = 7  # what the hello says now
        for listener in server.setting_listeners:
            listener(room)

        async def put_again() -> None:
            while link.stats.kv_puts < puts + len(room.groups):
                await asyncio.sleep(0.02)

        await asyncio.wait_for(put_again(), 2 * timeout)
        entry = await kv.get("default.20")
        assert entry.value is not None
        record = HelloRecord.unpack(entry.value)
        assert from_wire(record.hello).stream == 7
    finally:
        await link.close()
        await nc.close()
    assert link._on_setting not in server.setting_listeners


# ---------------------------------------------------------------------------------------------- in process
class FakeRoom:
    """A room without an engine: real Groups, a real Hello; the test publishes its frames."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.groups = {f: Group(f) for f in (20, 30, 60)}
        self.stream = 0

    def hello(self, fps: int) -> Hello:
        return Hello(fps=fps, joint_names=("root", "head"), parents=(-1, 0), rest_offsets=np.zeros((2, 3), np.float32),
                     latency_s=0.0, state="streaming" if self.stream else "waiting", stream=self.stream)


class FakeServer:
    def __init__(self, *names: str) -> None:
        self.rooms = {n: FakeRoom(n) for n in names}
        self.room_listeners: list[Any] = []
        self.setting_listeners: list[Any] = []


def pose(seq: int) -> Pose:
    return Pose(seq=seq, t=seq / 20, sent=time.time(), positions=np.full((2, 3), seq, np.float32), stream=1)


def test_addresses_subjects_and_message_kinds():
    a = BrokerAddress.parse("nats://h1:4222, h2:4223?namespace=stage_1&room=main")
    assert a.servers == ("nats://h1:4222", "nats://h2:4223") and a.namespace == "stage_1" and a.room == "main"
    assert BrokerAddress.parse("nats://h:1", namespace="x").namespace == "x"
    assert frames_filter("ns", "b", 30) == "ns.room.b.30.*"
    for bad in ("", "http://h:1", "nats://h:1?namespace=a.b", "nats://h:1?room=a.b"):
        with pytest.raises(ConfigError):
            BrokerAddress.parse(bad)
    p = pose(7)
    hello = FakeRoom("x").hello(20)
    status = Status(state="started", stream=1)
    assert [message_kind(m.to_wire()) for m in (p, hello, status)] == ["pose", "hello", "status"]
    assert pose_sent(p.to_wire()) == p.sent and pose_sent(hello.to_wire()) is None
    rec = HelloRecord("i1", hello.to_wire(), 1.0)
    assert HelloRecord.unpack(rec.pack()) == rec
    with pytest.raises(WireError):
        message_kind(b"not msgpack at all")
    with pytest.raises(WireError):
        HelloRecord.unpack(HelloRecord("i1", p.to_wire()).pack())


async def test_an_unreachable_broker_is_an_error_that_says_how_to_start_one():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens here
    with pytest.raises(ConfigError, match="nats-server"):
        await attach_broker(FakeServer("default"), f"nats://127.0.0.1:{port}")


async def test_the_engine_tap_never_waits_drops_only_frames_and_keeps_the_order(broker: str, timeout: float):
    url = _broker_url(_namespace("tap"), broker)
    addr = BrokerAddress.parse(url)
    server = FakeServer("default")
    nc = await connect_broker(addr, "test-engine")
    watcher = await connect_broker(addr, "test-watcher")
    got: list[tuple[str, bytes]] = []
    arrived = asyncio.Event()

    async def on_msg(msg: Any) -> None:
        got.append((msg.subject, msg.data))
        arrived.set()

    try:
        await watcher.subscribe(frames_filter(addr.namespace, "default", 20), cb=on_msg)
        await watcher.flush()
        kv = await hello_store(nc.jetstream(), addr, create=True)
        assert kv is not None
        link = BrokerLink(server, nc, kv, addr, outbox=4)
        await link.start()  # three hellos (one per fps) queued and sent
        group = server.rooms["default"].groups[20]
        while sum(1 for _, d in got if message_kind(d) == "hello") < 1:
            await asyncio.wait_for(arrived.wait(), timeout)
            arrived.clear()
        got.clear()
        server.rooms["default"].stream = 1
        for seq in range(10):  # all at once, without yielding: the outbox takes 4, the tap never waits
            group.publish(pose(seq))
        group.publish(Status(state="started", stream=1), is_frame=False)
        assert link.stats.dropped_outbox == 6
        while len(got) < 4 + 2:  # 4 frames, the status, the new hello: nothing else at 20 fps
            await asyncio.wait_for(arrived.wait(), timeout)
            arrived.clear()
        while got and message_kind(got[0][1]) != "pose":  # a periodic hello sent before the burst
            del got[0]
        while len(got) < 4 + 2:
            await asyncio.wait_for(arrived.wait(), timeout)
            arrived.clear()
        kinds = [message_kind(d) for _, d in got]
        assert kinds[:6] == ["pose"] * 4 + ["status", "hello"]
        assert [from_wire(d).seq for _, d in got[:4]] == [0, 1, 2, 3]
        assert from_wire(got[5][1]).stream == 1 and all(s.endswith(link.instance) for s, _ in got)
        entry = await kv.get("default.20")
        assert HelloRecord.unpack(entry.value or b"").hello == got[5][1]  # the KV store has the latest hello
        await link.close()
        with pytest.raises(Exception):  # noqa: B017 (nats-py's KeyNotFoundError / KeyDeletedError)
            await kv.get("default.20")  # a stopped engine's hellos are gone
    finally:
        await watcher.close()
        if not nc.is_closed:
            await nc.close()
        await _drop_bucket(url)


@contextlib.asynccontextmanager
async def fake_engine_and_relay(broker: str, tag: str, **relay_cfg: Any) -> AsyncIterator[tuple[FakeServer, Relay]]:
    """A FakeServer room "default" linked to the broker in its own namespace, and a Relay (port 0) reading it."""
    url = _broker_url(_namespace(tag), broker)
    server = FakeServer("default")
    link = await attach_broker(server, url)
    try:
        r = Relay(BrokerAddress.parse(url), RelayConfig(port=0, linger_s=0, web_root=None, **relay_cfg))
        await r.start()
        try:
            yield server, r
        finally:
            await r.stop()
    finally:
        await link.close()
        await _drop_bucket(url)


async def test_relay_http_answers(broker: str, timeout: float):
    async with fake_engine_and_relay(broker, "http") as (server, r):
        for path, code in (("/poses/bad.name", 400), ("/poses?fps=25", 400), ("/poses/nobody", 404), ("/x", 404)):
            with pytest.raises(InvalidStatus) as refused:
                await connect(r.url(path).replace("http://", "ws://"), open_timeout=timeout)
            assert refused.value.response.status_code == code, path
        async with connect(r.url("/poses?fps=20"), compression=None) as ws:
            hello = from_wire(await asyncio.wait_for(ws.recv(), timeout))
            assert isinstance(hello, Hello) and hello.fps == 20
            await asyncio.wait_for(r.wait_for(lambda rl: rl.n_subscribers == 1), timeout)
            server.rooms["default"].groups[20].publish(pose(0))
            got = from_wire(await asyncio.wait_for(ws.recv(), timeout))
            assert isinstance(got, Pose) and got.seq == 0
        await asyncio.wait_for(r.wait_for(lambda rl: not rl.feeds), timeout)  # the last viewer left: unsubscribed
        h = r.health()
        assert h["viewers"] == 0 and h["viewers_total"] == 1 and h["frames_sent"] == 1
        assert "choreograph_relay_up 1" in r.metrics_text()


async def test_a_stray_hello_on_the_frames_subject_does_not_take_the_room(broker: str, timeout: float):
    """Anything on the broker may publish: a 'hello' that does not decode, or from an id no engine has, is dropped
    (before, it closed the viewers with 1012 and was the next viewer's hello)."""
    import msgpack

    from stream.broker.subjects import frames_subject

    async with fake_engine_and_relay(broker, "stray") as (server, r):
        async with connect(r.url("/poses?fps=20"), compression=None) as ws:
            first = await asyncio.wait_for(ws.recv(), timeout)
            await asyncio.wait_for(r.wait_for(lambda rl: rl.n_subscribers == 1), timeout)
            addr = BrokerAddress.parse(_broker_url(_namespace("stray"), broker))
            nc = await connect_broker(addr, "stray")
            try:
                for instance in ("zzzz", "0" * 20):  # a bad id; a good one with a hello that does not decode
                    await nc.publish(frames_subject(addr.namespace, "default", 20, instance),
                                     msgpack.packb({"type": "hello"}))
                await nc.flush()
            finally:
                await nc.close()
            server.rooms["default"].groups[20].publish(pose(0))  # the viewer is still the engine's
            got = from_wire(await asyncio.wait_for(ws.recv(), timeout))
            assert isinstance(got, Pose) and got.seq == 0
        async with connect(r.url("/poses?fps=20"), compression=None) as late:
            assert await asyncio.wait_for(late.recv(), timeout) == first


async def test_an_engine_that_stops_cleanly_closes_the_relays_viewers_and_its_room_is_gone(broker: str,
                                                                                        timeout: float):
    """The engine's clean stop says so on each room's frames subject: the relay closes that room's viewers with
    1001, as the engine closes its own, and a new viewer gets 404 (before, relay viewers sat on a silent socket
    and a new one got the dead engine's hello)."""
    from websockets.exceptions import ConnectionClosed

    url = _broker_url(_namespace("gone"), broker)
    server = FakeServer("default")
    link = await attach_broker(server, url)
    r = Relay(BrokerAddress.parse(url), RelayConfig(port=0, linger_s=60, web_root=None))
    await r.start()
    try:
        async with connect(r.url("/poses?fps=20"), compression=None) as ws:
            assert isinstance(from_wire(await asyncio.wait_for(ws.recv(), timeout)), Hello)
            await asyncio.wait_for(r.wait_for(lambda rl: rl.n_subscribers == 1), timeout)
            await link.close()
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    await asyncio.wait_for(ws.recv(), timeout)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
        with pytest.raises(InvalidStatus) as refused:
            await connect(r.url("/poses?fps=20"), open_timeout=timeout)
        assert refused.value.response.status_code == 404
    finally:
        await r.stop()
        await link.close()
        await _drop_bucket(url)


async def test_a_relay_checks_viewer_tokens_and_origins_like_the_server(broker: str, timeout: float):
    token = "t" * 8 + "0123456789abcdef"
    async with fake_engine_and_relay(broker, "access", subscriber_token=token,
                                     allowed_origins=("https://show.example",)) as (_, r):
        poses = r.url("/poses?fps=20").replace("http://", "ws://")
        good = {"Authorization": f"Bearer {token}"}
        for kw, code in (({}, 401), ({"additional_headers": {"Authorization": "Bearer " + "x" * 24}}, 401),
                         ({"origin": "https://evil.example", "additional_headers": good}, 403)):
            with pytest.raises(InvalidStatus) as refused:
                await connect(poses, open_timeout=timeout, **kw)
            assert refused.value.response.status_code == code, kw
        async with connect(f"{poses}&token={token}", compression=None, origin="https://show.example") as ws:
            assert isinstance(from_wire(await asyncio.wait_for(ws.recv(), timeout)), Hello)


async def test_the_browser_viewer_moves_to_the_next_relay_when_its_relay_dies(cluster: Cluster, tmp_path: Path,
                                                                            timeout: float):
    from stream.storage.paths import WEB_DIST

    exe = os.environ.get("CHOREO_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if not exe or not (WEB_DIST / "index.html").is_file():
        pytest.skip("Chromium or the built viewer (cd web && npm ci && npm run build) is missing; CI has both")
    try:
        from playwright.async_api import async_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install playwright; no browser download is needed)")
    doomed = relay(tmp_path, cluster.url, "relay-doomed")
    await asyncio.to_thread(doomed.ready, 3 * timeout)
    a_base, doomed_base = cluster.a.poses().split("/poses")[0], doomed.poses().split("/poses")[0]
    page_url = f"{doomed.http('/')}?fps=20&servers={doomed_base},{a_base}"
    errors: list[str] = []
    try:
        async with async_playwright() as p:
            browser = await p.chromium.launch(executable_path=exe, headless=True,
                                              args=["--no-sandbox", "--use-angle=swiftshader",
                                                    "--enable-unsafe-swiftshader"])
            try:
                page = await browser.new_page()
                page.on("pageerror", lambda e: errors.append(str(e)))
                await page.goto(page_url)
                await page.wait_for_function("window.__choreo && window.__choreo.frames > 10",
                                             timeout=3 * timeout * 1000)
                first = await page.evaluate("window.__choreo.url")
                t_before = await page.evaluate("window.__choreo.last.t")
                doomed.kill()
                await page.wait_for_function(f"window.__choreo.url.startsWith({a_base!r})", timeout=3 * timeout * 1000)
                n = await page.evaluate("window.__choreo.frames")
                await page.wait_for_function(f"window.__choreo.frames > {n + 10}", timeout=3 * timeout * 1000)
                t_after = await page.evaluate("window.__choreo.last.t")
                connections = await page.evaluate("window.__choreo.connections")
                hud = await page.locator("#hud").inner_text()
            finally:
                await browser.close()
    finally:
        doomed.stop(timeout)
    assert first.startswith(doomed_base) and connections == 2
    assert t_after > t_before  # it goes on at the current music time
    assert a_base.split("//")[1] in hud  # the HUD says which server it is on
    assert not errors, errors
