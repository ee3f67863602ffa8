"""Benchmark the live server; one JSON line per measurement on stdout (progress on stderr).

    .venv/bin/python bench/bench_server.py                              # defaults: 100 subscribers
    .venv/bin/python bench/bench_server.py --subscribers 1000 --fps 30  # the issue's fan-out target
    .venv/bin/python bench/bench_server.py --models /tmp/quick_models   # before the embedded models exist

Starts `choreograph serve --replay SONG --loop --latency 0 --port 0` as a subprocess and reports:
- startup: seconds from spawning the process to its "ready" line (library, models, warm-up, listening);
- latency: a loopback client at 20 fps: how late each frame for music time t arrives after the music
  played t (status/hello `epoch_t0` + t), p50/p99/max ms and the share within 150 ms;
- hop: the server's own per-hop engine time (GET /healthz: mel + window + engine step), p50/p99;
- fanout: N subscribers at --fps from a load generator in another process (this script with
  --loadgen): share of frames no more than 100 ms late, frames missed (seq gaps), and the server's
  resident memory before, during and after.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import re
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
from common import REPO, SONG, cpu_s, emit, logger  # bench/common.py (bench/ is the script's folder)

sys.path.insert(0, str(REPO))

from engine.wire import Hello, Pose, Status, from_wire  # noqa: E402

log = logger("bench_server")


def rss_mb(pid: int) -> float:
    m = re.search(r"VmRSS:\s+(\d+) kB", Path(f"/proc/{pid}/status").read_text())
    return round(int(m.group(1)) / 1024, 1) if m else float("nan")


def pct(a: np.ndarray, q: float) -> float:
    return round(float(np.percentile(a, q)), 1) if a.size else float("nan")


async def subscribe(url: str, seconds: float, out: list[tuple[int, float, float, float]],
                    ready: asyncio.Event | None = None) -> None:
    """Record (seq, t, due, received) of every pose for ``seconds``; due = epoch_t0 + t."""
    from websockets.asyncio.client import connect

    async with connect(url, compression=None, max_size=None, open_timeout=60) as ws:
        hello = from_wire(await ws.recv())
        assert isinstance(hello, Hello)
        t0 = hello.epoch_t0
        if ready is not None:
            ready.set()
        try:
            async with asyncio.timeout(seconds):
                async for data in ws:
                    now = time.time()
                    msg = from_wire(data)
                    if isinstance(msg, Status) and msg.state == "started":
                        t0 = msg.epoch_t0
                    elif isinstance(msg, Pose) and t0 > 0:
                        out.append((msg.seq, msg.t, t0 + msg.t, now))
        except TimeoutError:
            pass


def summarise(rows: list[tuple[int, float, float, float]], within_ms: float) -> dict[str, Any]:
    if not rows:
        return {"frames": 0}
    a = np.asarray(rows)
    late = (a[:, 3] - a[:, 2]) * 1000.0
    return {"frames": len(rows), "late_p50_ms": pct(late, 50), "late_p99_ms": pct(late, 99),
            "late_max_ms": round(float(late.max()), 1),
            f"within_{within_ms:g}ms": round(float(np.mean(late <= within_ms)), 4)}


async def loadgen(url: str, n: int, seconds: float) -> None:
    """Open n subscribers (staggered), record for ``seconds``, print one JSON line of raw results."""
    per: list[list[tuple[int, float, float, float]]] = [[] for _ in range(n)]
    ready = [asyncio.Event() for _ in range(n)]
    tasks = []
    for i in range(n):
        tasks.append(asyncio.create_task(subscribe(url, seconds, per[i], ready[i])))
        if i % 50 == 49:
            await asyncio.gather(*(r.wait() for r in ready[: i + 1]))
    res = await asyncio.gather(*tasks, return_exceptions=True)
    errors = [repr(r) for r in res if isinstance(r, BaseException)]
    late = [round((r[3] - r[2]) * 1000.0, 1) for p in per for r in p]
    missed = sum(int(np.sum(np.diff([r[0] for r in p]) - 1)) for p in per if len(p) > 1)
    print(json.dumps({"late_ms": late, "connected": n - len(errors), "missed": missed, "errors": errors[:3]}),
          flush=True)


def run_loadgen(url: str, n: int, procs: int, seconds: float, server_pid: int) -> dict[str, Any]:
    """n subscribers split over ``procs`` load-generator processes; merged results and server RSS samples."""
    sizes = [n // procs + (1 if i < n % procs else 0) for i in range(procs)]
    gens = [subprocess.Popen([sys.executable, __file__, "--loadgen", url, "--subscribers", str(k),
                              "--fanout-seconds", str(seconds)], stdout=subprocess.PIPE, text=True)
            for k in sizes if k]
    samples: list[float] = []
    outs = []
    for g in gens:
        while True:
            try:
                out, _ = g.communicate(timeout=2.0)
                outs.append(out)
                break
            except subprocess.TimeoutExpired:
                samples.append(rss_mb(server_pid))
    late: list[float] = []
    connected = missed = 0
    errors: list[str] = []
    for out in outs:
        if not out.strip():
            errors.append("load generator failed")
            continue
        r = json.loads(out.strip().splitlines()[-1])
        late += r["late_ms"]
        connected += r["connected"]
        missed += r["missed"]
        errors += r["errors"]
    a = np.asarray(late)
    res: dict[str, Any] = {"subscribers": n, "loadgen_processes": len(gens), "connected": connected,
                           "frames": int(a.size), "missed_frames": missed, "errors": errors[:3]}
    if a.size:
        res.update(late_p50_ms=pct(a, 50), late_p99_ms=pct(a, 99), late_max_ms=round(float(a.max()), 1),
                   within_100ms=round(float(np.mean(a <= 100.0)), 4))
    res["rss_samples"] = samples
    return res


def start_server(args: argparse.Namespace) -> tuple[subprocess.Popen[str], float, str, str]:
    cmd = [sys.executable, "-m", "stream.cli", "serve", "--replay", str(args.song), "--loop", "--latency", "0",
           "--port", "0", "--k", str(args.k)]
    if args.models:
        cmd += ["--models", str(args.models)]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert proc.stdout is not None
    ready_line, url = "", ""
    for line in proc.stdout:
        if line.startswith("choreograph serve: ready"):
            ready_line = line.strip()
        if line.strip().startswith("poses"):
            url = line.split()[1]
            break
    if not url:
        raise SystemExit(f"server did not start (exit {proc.wait()})")
    return proc, time.monotonic() - t0, url, ready_line


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--song", type=Path, default=SONG)
    ap.add_argument("--models", type=Path, default=None, help="model folder (default: the embedded models)")
    ap.add_argument("--k", type=int, default=512)
    ap.add_argument("--latency-seconds", type=float, default=15.0, help="how long the latency client listens")
    ap.add_argument("--subscribers", type=int, default=100)
    ap.add_argument("--fps", type=int, default=30)
    ap.add_argument("--fanout-seconds", type=float, default=15.0)
    ap.add_argument("--loadgen-procs", type=int, default=1, help="load-generator processes (default 1)")
    ap.add_argument("--loadgen", metavar="URL", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.loadgen:
        asyncio.run(loadgen(args.loadgen, args.subscribers, args.fanout_seconds))
        return 0

    proc, startup, url, ready_line = start_server(args)
    base = url.split("/poses")[0].replace("ws://", "http://")
    env = {"machine": platform.node(), "cpus": os.cpu_count(), "k": args.k,
           "models": str(args.models or "embedded")}
    try:
        emit(bench="startup", ready_s=round(startup, 2), server_says=ready_line, **env)
        log(f"server at {url}; latency client for {args.latency_seconds:g} s")
        rows: list[tuple[int, float, float, float]] = []
        asyncio.run(subscribe(url, args.latency_seconds, rows))
        emit(bench="latency", mode="--latency 0, replay at real time, 20 fps, loopback",
             **summarise(rows, 150.0), **env)
        health = json.loads(urllib.request.urlopen(f"{base}/healthz", timeout=10).read())
        emit(bench="hop", hops=health["hops"], **health["hop_compute_ms"], **env)
        log(f"fan-out: {args.subscribers} subscribers at {args.fps} fps for {args.fanout_seconds:g} s")
        rss0 = rss_mb(proc.pid)
        cpu0, wall0 = cpu_s(proc.pid), time.monotonic()
        fan_url = url.replace("fps=20", f"fps={args.fps}")
        result = run_loadgen(fan_url, args.subscribers, args.loadgen_procs, args.fanout_seconds, proc.pid)
        samples = result.pop("rss_samples")
        server_cpu = round(100 * (cpu_s(proc.pid) - cpu0) / (time.monotonic() - wall0), 1)
        h2 = json.loads(urllib.request.urlopen(f"{base}/healthz", timeout=10).read())
        emit(bench="fanout", fps=args.fps, **result, server_rss_mb_before=rss0,
             server_rss_mb_max=max(samples) if samples else rss0, server_rss_mb_after=rss_mb(proc.pid),
             server_cpu_percent=server_cpu, server_frames_dropped=h2["frames_dropped"],
             server_closed_stalled=h2["subscribers_closed_stalled"],
             hop_p50_ms=h2["hop_compute_ms"]["p50_ms"], hop_p99_ms=h2["hop_compute_ms"]["p99_ms"], **env)
    finally:
        proc.send_signal(2)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
    return 0


if __name__ == "__main__":
    sys.exit(main())
