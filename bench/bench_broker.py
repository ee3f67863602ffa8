"""Benchmark broker mode; one JSON line per measurement on stdout (progress on stderr).

    .venv/bin/python bench/bench_broker.py                            # the issue's size: 3 relays, 3,000 viewers
    .venv/bin/python bench/bench_broker.py --viewers 300 --seconds 10  # a smaller run
    .venv/bin/python bench/bench_broker.py --broker nats://127.0.0.1:4222 --broker-pid 1234  # an existing broker

Starts a private nats-server with JetStream on a free port (unless --broker), one engine (`choreograph serve
--replay SONG --loop --broker URL`) and --relays `choreograph relay` processes, all on loopback, and reports:
- hop: the added latency of the broker latency, engine publish (the pose's ``sent``) to relay send (the relay's
  offer to its viewers, GET /healthz ``broker_latency_ms``), p50/p99, with one viewer per relay; and the same
  viewer's end-to-end lateness through a relay next to a viewer of the engine itself;
- fanout: --viewers viewers at --fps spread over the relays, from one load-generator process per relay
  (a minimal WebSocket client: one read, one header parse and one 8-byte float per frame): share of frames
  received no more than 100 ms after the engine sent them, missed frames (seq gaps), CPU % of each relay,
  of the broker, of the engine and of the load generators over the window.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import platform
import queue
import secrets
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
from common import REPO, SONG, cpu_s, emit, logger  # bench/common.py (bench/ is the script's folder)

sys.path.insert(0, str(REPO))

from stream.broker.subjects import pose_sent  # noqa: E402

NATS_SERVER = shutil.which("nats-server") or "/usr/sbin/nats-server"
MAX_MS = 5000  # lateness histogram: 1-ms bins up to this, the rest in the last bin
_SEQ = b"\xa3seq"


log = logger("bench_broker")


def machine_busy() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine so far, all cores."""
    f = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = f[3] + f[4]
    return (sum(f) - idle) / os.sysconf("SC_CLK_TCK"), sum(f) / os.sysconf("SC_CLK_TCK")


def hist_pct(h: np.ndarray, q: float) -> float:
    c = np.cumsum(h)
    return float(np.searchsorted(c, q / 100.0 * c[-1])) if c[-1] else float("nan")


# ---------------------------------------------------------------------------------------------- load generator
class Viewer(asyncio.Protocol):
    """A minimal WebSocket client: the upgrade, then server frames parsed in place (no per-message objects)."""

    def __init__(self, gen: LoadGen, path: str, host: str) -> None:
        self.gen, self.path, self.host = gen, path, host
        self.buf = bytearray()
        self.upgraded = False
        self.hello = False
        self.last_seq = -1
        self.transport: asyncio.Transport | None = None
        self.ready = asyncio.get_running_loop().create_future()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        key = base64.b64encode(secrets.token_bytes(16)).decode()
        transport.write((f"GET {self.path} HTTP/1.1\r\nHost: {self.host}\r\nUpgrade: websocket\r\n"
                         f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
                         ).encode())

    def data_received(self, data: bytes) -> None:
        buf = self.buf
        buf += data
        if not self.upgraded:
            end = buf.find(b"\r\n\r\n")
            if end < 0:
                return
            if not buf.startswith(b"HTTP/1.1 101"):
                if not self.ready.done():
                    self.ready.set_exception(ConnectionError(bytes(buf[:60]).decode(errors="replace")))
                return
            del buf[:end + 4]
            self.upgraded = True
        now = time.time()
        i, n = 0, len(buf)
        while n - i >= 2:
            b1 = buf[i + 1] & 0x7F
            h = 2
            if b1 == 126:
                if n - i < 4:
                    break
                b1, h = struct.unpack_from(">H", buf, i + 2)[0], 4
            elif b1 == 127:
                if n - i < 10:
                    break
                b1, h = struct.unpack_from(">Q", buf, i + 2)[0], 10
            if n - i < h + b1:
                break
            op = buf[i] & 0x0F
            start = i + h
            i = start + b1
            if op == 2:
                self._message(bytes(buf[start:i]), now)
            elif op == 9:  # ping: answer, masked (a client's frames always are)
                self._send(10, bytes(buf[start:i]))
            elif op == 8:
                self.gen.closed += 1
        del buf[:i]

    def _message(self, msg: bytes, now: float) -> None:
        if not self.hello:
            self.hello = True
            if not self.ready.done():
                self.ready.set_result(None)
            return
        if msg[6] != 0xA4:  # not a pose (status)
            return
        g = self.gen
        if not g.recording:
            return
        sent = pose_sent(msg)
        if sent is not None:
            g.hist[min(MAX_MS, max(0, int((now - sent) * 1000.0)))] += 1
        j = msg.find(_SEQ) + 4
        b = msg[j]
        seq = b if b < 0x80 else int.from_bytes(msg[j + 1:j + 1 + {0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}[b]], "big")
        if self.last_seq >= 0 and seq > self.last_seq + 1:
            g.missed += seq - self.last_seq - 1
        self.last_seq = seq

    def _send(self, op: int, payload: bytes) -> None:
        mask = secrets.token_bytes(4)
        body = bytes(c ^ mask[k % 4] for k, c in enumerate(payload))
        if self.transport is not None:
            self.transport.write(bytes([0x80 | op, 0x80 | len(payload)]) + mask + body)

    def connection_lost(self, exc: Exception | None) -> None:
        self.gen.lost += 1
        if not self.ready.done():
            self.ready.set_exception(exc or ConnectionError("closed"))


class LoadGen:
    def __init__(self) -> None:
        self.hist = np.zeros(MAX_MS + 1, np.int64)
        self.missed = self.closed = self.lost = 0
        self.recording = False


async def loadgen(url: str, n: int, seconds: float) -> None:
    """n viewers of ``url``; 'ready' on stdout once all have their hello, record after 'go' on stdin, print results."""
    try:
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, max(soft, n + 256)), hard))
    except (ImportError, ValueError, OSError):
        pass
    u = urlsplit(url)
    host, port = u.hostname or "127.0.0.1", u.port or 80
    path = f"{u.path}?{u.query}" if u.query else u.path
    gen = LoadGen()
    loop = asyncio.get_running_loop()
    viewers: list[Viewer] = []
    errors: list[str] = []
    for k in range(0, n, 100):  # in batches, so the relay's accept queue never overflows
        batch = []
        for _ in range(min(100, n - k)):
            v = Viewer(gen, path, f"{host}:{port}")
            try:
                await loop.create_connection(lambda v=v: v, host, port)  # type: ignore[misc]
            except OSError as exc:
                errors.append(repr(exc))
                continue
            batch.append(v)
        for v in batch:
            try:
                await asyncio.wait_for(v.ready, 60)
                viewers.append(v)
            except (OSError, TimeoutError) as exc:
                errors.append(repr(exc))
    print(json.dumps({"ready": len(viewers)}), flush=True)
    await loop.run_in_executor(None, sys.stdin.readline)
    gen.recording = True
    await asyncio.sleep(seconds)  # the measurement window itself
    gen.recording = False
    print(json.dumps({"hist": {str(i): int(c) for i, c in enumerate(gen.hist) if c}, "connected": len(viewers),
                      "missed": gen.missed, "closed_by_relay": gen.closed, "lost": gen.lost,
                      "errors": errors[:3]}), flush=True)
    await loop.run_in_executor(None, sys.stdin.readline)  # connected until the relays' health was read
    for v in viewers:
        if v.transport is not None:
            v.transport.abort()


# ---------------------------------------------------------------------------------------------- processes
class Proc:
    def __init__(self, cmd: list[str], what: str, ready: str, stdin: bool = False) -> None:
        self.what = what
        self.p = subprocess.Popen(cmd, cwd=REPO, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                  env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.out: queue.Queue[str | None] = queue.Queue()
        self.err: list[str] = []
        threading.Thread(target=self._pump, args=(self.p.stdout, self.out), daemon=True).start()
        threading.Thread(target=self._keep, args=(self.p.stderr,), daemon=True).start()
        self.lines: list[str] = []
        if ready:
            self.wait(ready, 120)

    @staticmethod
    def _pump(stream: Any, q: queue.Queue[str | None]) -> None:
        for line in stream:
            q.put(line)
        q.put(None)

    def _keep(self, stream: Any) -> None:
        for line in stream:
            self.err.append(line)
            del self.err[:-50]

    def wait(self, prefix: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self.out.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise SystemExit(f"{self.what}: no {prefix!r} within {timeout} s: {''.join(self.err)}") from None
            if line is None:
                raise SystemExit(f"{self.what} exited ({self.p.wait()}): {''.join(self.err)}")
            self.lines.append(line)
            if line.strip().startswith(prefix):
                return line.strip()

    def base(self) -> str:
        line = next(ln for ln in self.lines if ln.strip().startswith("poses"))
        return line.split()[1].split("/poses")[0]

    def health(self) -> dict[str, Any]:
        """GET /healthz ({} when a saturated relay does not answer within its handshake timeout, three times)."""
        for _ in range(3):
            try:
                with urllib.request.urlopen(self.base().replace("ws://", "http://") + "/healthz", timeout=60) as r:
                    return dict(json.loads(r.read()))
            except OSError as exc:
                log(f"{self.what}: /healthz: {exc}")
        return {}

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(2)
            try:
                self.p.wait(20)
            except subprocess.TimeoutExpired:
                self.p.kill()


def private_broker(store: Path) -> tuple[subprocess.Popen[str], str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = subprocess.Popen([NATS_SERVER, "-a", "127.0.0.1", "-p", str(port), "-js", "-sd", str(store)],
                         stderr=subprocess.PIPE, text=True)
    assert p.stderr is not None
    for line in p.stderr:
        if "Server is ready" in line:
            break
    else:
        raise SystemExit(f"nats-server did not start (exit {p.wait()})")
    threading.Thread(target=lambda: [None for _ in p.stderr], daemon=True).start()  # type: ignore[union-attr]
    return p, f"nats://127.0.0.1:{port}"


async def one_viewer(url: str, seconds: float) -> list[float]:
    """End-to-end lateness (receive - sent, ms) of every pose one ordinary client gets in ``seconds``."""
    from websockets.asyncio.client import connect

    from engine.wire import Pose, from_wire

    out: list[float] = []
    async with connect(url, compression=None, max_size=None) as ws:
        await ws.recv()
        try:
            async with asyncio.timeout(seconds):
                async for data in ws:
                    now = time.time()
                    msg = from_wire(data)
                    if isinstance(msg, Pose):
                        out.append((now - msg.sent) * 1000.0)
        except TimeoutError:
            pass
    return out


def pcts(a: list[float]) -> dict[str, float]:
    x = np.asarray(a)
    return {"p50_ms": round(float(np.percentile(x, 50)), 2), "p99_ms": round(float(np.percentile(x, 99)), 2),
            "n": int(x.size)} if x.size else {"n": 0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--song", type=Path, default=SONG)
    ap.add_argument("--models", type=Path, default=None, help="model folder (default: the embedded models)")
    ap.add_argument("--k", type=int, default=512)
    ap.add_argument("--relays", type=int, default=3)
    ap.add_argument("--viewers", type=int, default=3000, help="viewers in all, split evenly over the relays")
    ap.add_argument("--fps", type=int, default=30)
    ap.add_argument("--seconds", type=float, default=20.0, help="fan-out measurement window")
    ap.add_argument("--hop-seconds", type=float, default=10.0, help="broker-hop measurement window")
    ap.add_argument("--broker", default=None, help="use this broker instead of a private nats-server")
    ap.add_argument("--broker-pid", type=int, default=None, help="with --broker: its pid, for its CPU")
    ap.add_argument("--loadgen", metavar="URL", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.loadgen:
        asyncio.run(loadgen(args.loadgen, args.n, args.seconds))
        return 0

    env = {"machine": platform.node(), "cpus": os.cpu_count(), "k": args.k}
    procs: list[Proc] = []
    broker_proc = None
    with tempfile.TemporaryDirectory() as tmp:
        try:
            if args.broker:
                url, broker_pid = args.broker, args.broker_pid
            else:
                broker_proc, url = private_broker(Path(tmp) / "js")
                broker_pid = broker_proc.pid
            url = f"{url}?namespace=bench{os.getpid()}"
            cmd = [sys.executable, "-m", "stream.cli", "serve", "--replay", str(args.song), "--loop", "--port", "0",
                   "--k", str(args.k), "--broker", url] + (["--models", str(args.models)] if args.models else [])
            log("starting the engine")
            eng = Proc(cmd, "engine", "Ctrl-C stops.")
            procs.append(eng)
            relays = [Proc([sys.executable, "-m", "stream.cli", "relay", "--broker", url, "--port", "0",
                            "--max-viewers", str(args.viewers + 100)], f"relay {i}", "Ctrl-C stops.")
                      for i in range(args.relays)]
            procs += relays
            log(f"engine and {len(relays)} relay(s) up; broker latency for {args.hop_seconds:g} s")

            async def hop() -> tuple[list[float], list[list[float]]]:
                direct = asyncio.create_task(one_viewer(f"{eng.base()}/poses?fps={args.fps}", args.hop_seconds))
                via = [asyncio.create_task(one_viewer(f"{r.base()}/poses?fps={args.fps}", args.hop_seconds))
                       for r in relays]
                return await direct, [await v for v in via]

            direct, via = asyncio.run(hop())
            hops = [r.health()["broker_latency_ms"] for r in relays]
            emit(bench="broker_latency", what="engine publish (pose.sent) -> relay send, loopback, 1 viewer per relay",
                 fps=args.fps, relays=[{"p50_ms": h["p50_ms"], "p99_ms": h["p99_ms"]} for h in hops],
                 viewer_direct=pcts(direct), viewer_via_relay=pcts([x for v in via for x in v]), **env)

            sizes = [args.viewers // len(relays) + (1 if i < args.viewers % len(relays) else 0)
                     for i in range(len(relays))]
            log(f"fan-out: {args.viewers} viewers at {args.fps} fps over {len(relays)} relays")
            gens = [Proc([sys.executable, __file__, "--loadgen", f"{r.base()}/poses?fps={args.fps}", "--n", str(k),
                          "--seconds", str(args.seconds)], f"loadgen {i}", "", stdin=True)
                    for i, (r, k) in enumerate(zip(relays, sizes, strict=True))]
            procs += gens
            ready = [json.loads(g.wait("{", 300))["ready"] for g in gens]
            log(f"connected {sum(ready)} viewers; recording {args.seconds:g} s")
            pids = {"relays": [r.p.pid for r in relays], "engine": [eng.p.pid], "loadgens": [g.p.pid for g in gens],
                    "broker": [broker_pid] if broker_pid else []}
            cpu0 = {k: [cpu_s(p) for p in v] for k, v in pids.items()}
            busy0, total0 = machine_busy()
            t0 = time.monotonic()
            for g in gens:
                assert g.p.stdin is not None
                g.p.stdin.write("go\n")
                g.p.stdin.flush()
            results = [json.loads(g.wait("{", args.seconds + 120)) for g in gens]
            wall = time.monotonic() - t0
            used = {k: [cpu_s(p) - c0 for p, c0 in zip(v, cpu0[k], strict=True)] for k, v in pids.items()}
            cpu = {k: [round(100 * x / wall, 1) for x in v] for k, v in used.items()}
            busy1, total1 = machine_busy()
            machine = round(100 * (busy1 - busy0) / (total1 - total0) * (os.cpu_count() or 1), 1)
            ours = sum(sum(v) for v in cpu.values())
            hist = np.zeros(MAX_MS + 1, np.int64)
            for r in results:
                for k, c in r["hist"].items():
                    hist[int(k)] += c
            healths = [r.health() for r in relays]
            for g in gens:
                assert g.p.stdin is not None
                g.p.stdin.write("bye\n")
                g.p.stdin.flush()
            frames = int(hist.sum())
            emit(bench="broker_fanout", relays=len(relays), viewers=args.viewers, fps=args.fps,
                 seconds=args.seconds, connected=sum(r["connected"] for r in results), frames=frames,
                 expected_frames=int(sum(r["connected"] for r in results) * args.fps * args.seconds),
                 on_time_100ms=round(float(hist[:101].sum() / max(1, frames)), 4),
                 late_p50_ms=hist_pct(hist, 50), late_p99_ms=hist_pct(hist, 99),
                 missed_frames=sum(r["missed"] for r in results),
                 relay_frames_dropped=[h.get("frames_dropped") for h in healths],
                 relay_closed_stalled=[h.get("subscribers_closed_stalled") for h in healths],
                 relay_skipped_behind=[h.get("frames_skipped_behind") for h in healths],
                 relay_cpu_percent=cpu["relays"], broker_cpu_percent=cpu["broker"][0] if cpu["broker"] else None,
                 relay_us_per_viewer_frame=round(1e6 * sum(used["relays"]) / max(1, frames), 2),  # process CPU time
                 engine_cpu_percent=cpu["engine"][0], loadgen_cpu_percent=cpu["loadgens"],
                 machine_cpu_percent=machine, others_cpu_percent=round(machine - ours, 1),
                 errors=[e for r in results for e in r["errors"]][:3], **env)
        finally:
            for p in reversed(procs):
                p.stop()
            if broker_proc is not None:
                broker_proc.kill()
                broker_proc.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
