"""Benchmark the live stream as an outside viewer sees it, the hop inside the server, idle cost and start-up.

    .venv/bin/python bench/bench_live.py                  # everything (about 5 minutes)
    .venv/bin/python bench/bench_live.py --only stream    # or: idle, start
    .venv/bin/python bench/bench_live.py --seconds 30     # longer windows

One JSON line per measurement on stdout (progress on stderr); each figure is a median over the runs
where there are several, and every new figure has its same-run baseline:
- stream: `choreograph serve --replay SONG --loop --latency 0` with 1 and 3 rooms (the others replay the
  same song), one viewer at 30 fps and one at 60 fps in every room (loopback, this process), recorded for
  --seconds after --warm seconds: lateness (arrival - (epoch_t0 + t)) p50/p99/max, inter-frame gaps
  p50/p99/max and the count over 100 ms, the hop p50/p99 of each room (/healthz: wall time, and the engine
  thread's CPU time, which a busy machine does not inflate) and the server's CPU (process time / wall
  time). Baseline: the same with `--lead 0` (the node computed when it is due, as before this change).
- idle: the same server with no viewer at all: its CPU share of one core, 1 and 3 rooms.
- start: `python -c "import torch, librosa, numba"` (the imports of the issue's target), `python -c "import numpy,
  librosa, numba, websockets"` (the packages the server imports now), every module the server imports
  (SERVER_MODULES: its own, and those numba imports at its first kernel call) and, on a warm machine,
  `choreograph serve`'s ready time (its "ready" line) and streaming time (the first pose frame a viewer
  connected at once receives), both from launch; --starts runs each, interleaved; streaming - imports is the
  start's own cost (the issue's figure: at most 1 s), printed on stderr too.
- cold: one first start after installing (empty numba and clip-index caches): ready and streaming time and
  what it said.
- memory: `choreograph serve` with 1, 2 and 3 rooms and no viewer, --warm seconds after ready: VmRSS, RssAnon,
  RssFile and VmHWM (the most it ever held, its start included) from /proc/PID/status, and each room's cost.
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

log = logger("bench_live")


def loadavg() -> float:
    return float(Path("/proc/loadavg").read_text().split()[0])


def q(a: np.ndarray, p: float) -> float | None:
    return round(float(np.percentile(a, p)), 1) if a.size else None


def proc_memory(pid: int) -> dict[str, int]:
    """VmRSS, RssAnon, RssFile and VmHWM of process ``pid`` (/proc/PID/status), MB."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "RssAnon", "RssFile", "VmHWM"):
            out[key] = int(value.split()[0]) // 1024
    return out


class Server:
    """`choreograph serve` in a subprocess; ``url(path)`` once it printed its ready line."""

    def __init__(self, args: argparse.Namespace, rooms: int, extra: list[str], env: dict[str, str] | None = None,
                 stderr: Any = subprocess.DEVNULL) -> None:
        cmd = [sys.executable, "-m", "stream.cli", "serve", "--replay", str(args.song), "--loop", "--latency", "0",
               "--port", "0", "--k", str(args.k), *extra]
        for i in range(1, rooms):
            cmd += ["--room", f"r{i}=replay:{args.song}"]
        self.rooms = ["default"] + [f"r{i}" for i in range(1, rooms)]
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=stderr, text=True,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1", **(env or {})))
        assert self.proc.stdout is not None
        self.ready_s = None
        self.base = ""
        for line in self.proc.stdout:
            if line.startswith("choreograph serve: ready"):
                self.ready_s = time.monotonic() - self.t0
            m = re.search(r"health\s+(http://\S+)/healthz", line)
            if m:
                self.base = m.group(1)
                break
        if not self.base:
            raise SystemExit(f"server did not start (exit {self.proc.wait()})")

    def first_pose_s(self) -> float:
        """Seconds from launch to the first pose frame of the default room (a viewer connecting now)."""

        async def first() -> float:
            from websockets.asyncio.client import connect

            async with connect(self.poses("default", 30), compression=None, max_size=None, open_timeout=60) as ws:
                async for data in ws:
                    if isinstance(from_wire(data), Pose):
                        return time.monotonic() - self.t0
            return float("nan")

        return asyncio.run(first())

    def memory(self) -> dict[str, int]:
        """VmRSS, RssAnon, RssFile and VmHWM of the server process, MB."""
        return proc_memory(self.proc.pid)

    def health(self) -> dict[str, Any]:
        return json.loads(urllib.request.urlopen(f"{self.base}/healthz", timeout=10).read())

    def poses(self, room: str, fps: int) -> str:
        path = "/poses" if room == "default" else f"/poses/{room}"
        return self.base.replace("http://", "ws://") + f"{path}?fps={fps}"

    def stop(self) -> None:
        self.proc.send_signal(2)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


async def viewer(url: str, warm_s: float, seconds: float) -> dict[str, Any]:
    """One viewer: frames for ``seconds`` after ``warm_s``; lateness and gaps between arrivals (ms)."""
    from websockets.asyncio.client import connect

    late: list[float] = []
    arrivals: list[float] = []
    seqs: list[int] = []
    async with connect(url, compression=None, max_size=None, open_timeout=60) as ws:
        hello = from_wire(await ws.recv())
        assert isinstance(hello, Hello)
        t0 = hello.epoch_t0
        start = time.monotonic()
        try:
            async with asyncio.timeout(warm_s + seconds):
                async for data in ws:
                    now, mono = time.time(), time.monotonic()
                    msg = from_wire(data)
                    if isinstance(msg, Status) and msg.state == "started":
                        t0 = msg.epoch_t0
                    elif isinstance(msg, Pose) and mono - start >= warm_s:
                        late.append((now - (t0 + msg.t)) * 1000.0)
                        arrivals.append(mono)
                        seqs.append(msg.seq)
        except TimeoutError:
            pass
    a, g = np.asarray(late), np.diff(np.asarray(arrivals)) * 1000.0
    return {"frames": int(a.size), "missed": int(np.sum(np.diff(seqs) - 1)) if len(seqs) > 1 else 0,
            "late_p50_ms": q(a, 50), "late_p99_ms": q(a, 99), "late_max_ms": q(a, 100),
            "gap_p50_ms": q(g, 50), "gap_p99_ms": q(g, 99), "gap_max_ms": q(g, 100),
            "gaps_over_100ms": int(np.sum(g > 100.0))}


async def watch(srv: Server, fps_list: tuple[int, ...], warm_s: float, seconds: float) -> list[dict[str, Any]]:
    jobs = [(room, fps) for room in srv.rooms for fps in fps_list]
    res = await asyncio.gather(*(viewer(srv.poses(room, fps), warm_s, seconds) for room, fps in jobs))
    return [{"room": room, "fps": fps, **r} for (room, fps), r in zip(jobs, res, strict=True)]


def bench_stream(args: argparse.Namespace, env: dict[str, Any]) -> None:
    for rooms in args.rooms:
        for name, extra in (("lead 0.3 s (new)", []), ("lead 0 (baseline: node computed when due)", ["--lead", "0"])):
            log(f"stream: {rooms} room(s), {name}")
            srv = Server(args, rooms, extra)
            try:
                load0 = loadavg()
                c0, w0 = cpu_s(srv.proc.pid), time.monotonic()
                views = asyncio.run(watch(srv, (30, 60), args.warm, args.seconds))
                cpu = 100.0 * (cpu_s(srv.proc.pid) - c0) / (time.monotonic() - w0)
                h = srv.health()
            finally:
                srv.stop()
            hops = {r: {"wall": h["rooms"][r]["hop_compute_ms"], "cpu": h["rooms"][r].get("hop_cpu_ms")}
                    for r in srv.rooms}
            for fps in (30, 60):
                vs = [v for v in views if v["fps"] == fps]
                emit(bench="stream", variant=name, rooms=rooms, fps=fps, viewers_per_room=2,
                     late_p99_ms=max(v["late_p99_ms"] or 0 for v in vs),
                     gap_max_ms=max(v["gap_max_ms"] or 0 for v in vs),
                     gaps_over_100ms=sum(v["gaps_over_100ms"] for v in vs), per_room=vs,
                     hop_ms_per_room=hops, server_cpu_percent=round(cpu, 1), loadavg_before=load0,
                     loadavg_after=loadavg(), **env)


def bench_idle(args: argparse.Namespace, env: dict[str, Any]) -> None:
    for rooms in args.rooms:
        log(f"idle: {rooms} room(s), no viewer")
        srv = Server(args, rooms, [])
        try:
            time.sleep(args.warm)
            load0 = loadavg()
            c0, w0 = cpu_s(srv.proc.pid), time.monotonic()
            time.sleep(args.seconds)
            cpu = 100.0 * (cpu_s(srv.proc.pid) - c0) / (time.monotonic() - w0)
            h = srv.health()
        finally:
            srv.stop()
        emit(bench="idle", rooms=rooms, server_cpu_percent_of_a_core=round(cpu, 1),
             per_room_percent=round(cpu / rooms, 1),
             hop_ms_per_room={r: {"wall": h["rooms"][r]["hop_compute_ms"], "cpu": h["rooms"][r].get("hop_cpu_ms")}
                              for r in srv.rooms}, loadavg_before=load0,
             loadavg_after=loadavg(), **env)


IMPORTS = "import torch, librosa, numba"
"""The imports baseline of issue 23 (what the server imported before it stopped importing torch)."""
SERVER_IMPORTS = "import numpy, librosa, numba, websockets"
"""What the server imports now (no torch), the packages alone: the second baseline."""
SERVER_MODULES = ("import stream.cli.main, stream.live.sources, stream.net.server, stream.storage.loader; "
                  "from numba.core.registry import cpu_target; cpu_target.target_context.refresh()")
"""Every module `choreograph serve` imports before it reads anything (stream/cli/serve.py `_import_engine`):
the CLI, the server, the engine, and the modules numba imports at its first kernel call (its CPU target:
numba.np.arraymath and scipy.linalg for its BLAS check), the third baseline: the start's own cost is what the
server does beyond importing its code."""


def _timed(code: str) -> float:
    t = time.monotonic()
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)
    return time.monotonic() - t


def bench_start(args: argparse.Namespace, env: dict[str, Any]) -> None:
    imports, own, modules, ready, streaming = [], [], [], [], []
    for i in range(args.starts):
        imports.append(_timed(IMPORTS))
        own.append(_timed(SERVER_IMPORTS))
        modules.append(_timed(SERVER_MODULES))
        srv = Server(args, 1, [])
        ready.append(srv.ready_s or float("nan"))
        streaming.append(srv.first_pose_s())
        srv.stop()
        log(f"start {i + 1}/{args.starts}: imports {imports[-1]:.2f} s (without torch {own[-1]:.2f} s, the "
            f"server's modules {modules[-1]:.2f} s), ready {ready[-1]:.2f} s, streaming {streaming[-1]:.2f} s")
    imp, mine, mods = float(np.median(imports)), float(np.median(own)), float(np.median(modules))
    rdy, stm = float(np.median(ready)), float(np.median(streaming))
    log(f"start (median of {args.starts}): imports {imp:.2f} s, streaming {stm:.2f} s: the start's own cost "
        f"{stm - imp:.2f} s (issue 23: at most 1 s); against the packages the server imports ({mine:.2f} s) "
        f"{stm - mine:.2f} s; against every module it imports ({mods:.2f} s) {stm - mods:.2f} s")
    emit(bench="start", runs=args.starts, imports=IMPORTS, imports_s=round(imp, 2), server_imports=SERVER_IMPORTS,
         server_imports_s=round(mine, 2), server_modules=SERVER_MODULES, server_modules_s=round(mods, 2),
         ready_s=round(rdy, 2), streaming_s=round(stm, 2), ready_minus_imports_s=round(rdy - imp, 2),
         streaming_minus_imports_s=round(stm - imp, 2), streaming_minus_server_imports_s=round(stm - mine, 2),
         streaming_minus_server_modules_s=round(stm - mods, 2),
         imports_runs=[round(x, 2) for x in imports], server_imports_runs=[round(x, 2) for x in own],
         server_modules_runs=[round(x, 2) for x in modules],
         ready_runs=[round(x, 2) for x in ready], streaming_runs=[round(x, 2) for x in streaming],
         loadavg=loadavg(), **env)


def bench_cold(args: argparse.Namespace, env: dict[str, Any]) -> None:
    """A first start after installing: empty numba and clip-index caches (fresh folders for both)."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        cold = {"NUMBA_CACHE_DIR": f"{tmp}/numba", "CHOREOGRAPH_CACHE": f"{tmp}/cache"}
        log("cold start: empty numba and clip-index caches")
        with open(f"{tmp}/stderr.txt", "w+") as err:
            srv = Server(args, 1, [], cold, err)
            streaming = srv.first_pose_s()
            srv.stop()
            err.seek(0)
            said = [line.strip() for line in err if line.startswith("choreograph serve:")]
    log(f"cold start: ready {srv.ready_s or float('nan'):.1f} s, streaming {streaming:.1f} s")
    emit(bench="cold_start", ready_s=round(srv.ready_s or float("nan"), 2), streaming_s=round(streaming, 2),
         lines_on_stderr=len(said), first_lines=said[:3], progress_lines=[ln for ln in said if "%" in ln],
         loadavg=loadavg(), **env)


def bench_memory(args: argparse.Namespace, env: dict[str, Any]) -> None:
    """The server's memory with 1..3 rooms (no viewer), --warm seconds after ready, and each room's cost."""
    rows = {}
    for rooms in sorted({1, *args.rooms, 2}):
        srv = Server(args, rooms, [])
        try:
            time.sleep(args.warm)
            rows[rooms] = srv.memory()
        finally:
            srv.stop()
        log(f"memory: {rooms} room(s): {rows[rooms]}")
    n = sorted(rows)
    per_room = (rows[n[-1]]["VmRSS"] - rows[n[0]]["VmRSS"]) / max(n[-1] - n[0], 1)
    log(f"memory: one room {rows[1]['VmRSS']} MB resident (VmHWM {rows[1]['VmHWM']} MB), each room more "
        f"{per_room:.0f} MB")
    emit(bench="memory", warm_s=args.warm, per_rooms={str(k): v for k, v in rows.items()},
         per_room_mb=round(per_room, 1), **env)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--song", type=Path, default=SONG)
    ap.add_argument("--k", type=int, default=512)
    ap.add_argument("--seconds", type=float, default=15.0, help="measured window (default 15)")
    ap.add_argument("--warm", type=float, default=3.0, help="seconds after ready before measuring (default 3)")
    ap.add_argument("--rooms", type=int, nargs="+", default=[1, 3])
    ap.add_argument("--starts", type=int, default=3)
    ap.add_argument("--only", choices=("stream", "idle", "start", "cold", "memory"), action="append")
    args = ap.parse_args(argv)
    env = {"machine": platform.node(), "cpus": os.cpu_count(), "k": args.k, "song": args.song.name,
           "seconds": args.seconds}
    only = set(args.only or ("stream", "idle", "start", "cold", "memory"))
    if "cold" in only:
        bench_cold(args, env)
    if "start" in only:
        bench_start(args, env)
    if "memory" in only:
        bench_memory(args, env)
    if "idle" in only:
        bench_idle(args, env)
    if "stream" in only:
        bench_stream(args, env)
    return 0


if __name__ == "__main__":
    sys.exit(main())
