"""Fan-out CPU per viewer-frame: the server's own fan-out path (stream.net.fanout) without an engine.

    .venv/bin/python bench/bench_fanout.py                          # 1,000 and 3,000 viewers at 30 fps
    .venv/bin/python bench/bench_fanout.py --viewers 1000 --seconds 10
    .venv/bin/python bench/bench_fanout.py --baseline-repo /path/to/older/checkout   # same run, older fan-out

A subprocess serves /poses with the same Group / attend / Subscriber as `choreograph serve` and the relay,
publishing a real pose message (21 joints, 19 bones) at --fps; --viewers minimal WebSocket viewers (the
load generator of bench_broker.py, in --loadgen-procs processes) read it. Reported per variant: the
serving process's CPU time over the window divided by the frames the viewers received (microseconds per
viewer-frame: process time, so the load generators sharing the cores do not distort it), the frames
received against the frames sent, and the load generators' CPU. Variants in the same run: the event loop
(asyncio; uvloop when it is importable, `pip install .[fast]`) and, with --baseline-repo, the fan-out of
an older checkout on asyncio.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent


def emit(**row: Any) -> None:
    print(json.dumps(row), flush=True)


def log(msg: str) -> None:
    print(f"[bench_fanout] {msg}", file=sys.stderr, flush=True)


def cpu_s(pid: int) -> float:
    return sum(cpu_split(pid))


def cpu_split(pid: int) -> tuple[float, float]:
    """(user, system) CPU seconds of a process so far."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    tick = os.sysconf("SC_CLK_TCK")
    return int(f[11]) / tick, int(f[12]) / tick


async def serve(fps: int) -> None:
    """The serving side (run in the checkout under test): hello, then a pose every 1 / fps to every viewer."""
    import numpy as np
    from websockets.asyncio.server import serve as ws_serve

    from engine.wire import Hello, Pose
    from stream.net.config import SubscriberConfig
    from stream.net.fanout import FanoutStats, Group, attend

    try:
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    except (ImportError, ValueError, OSError):
        pass
    group, stats = Group(fps), FanoutStats()
    hello = Hello(fps=fps, joint_names=tuple(f"j{i}" for i in range(21)), parents=(-1,) + tuple(range(20)),
                  rest_offsets=np.zeros((21, 3), np.float32), latency_s=0.0, state="streaming").to_wire()

    async def noop() -> None:
        return None

    async def handler(ws: Any) -> None:
        await ws.send(hello)
        await attend(ws, group, stats, SubscriberConfig(queue_frames=32, stall_s=2.0, write_limit=2 ** 15), noop)

    rng = np.random.default_rng(0)
    async with ws_serve(handler, "127.0.0.1", 0, compression=None, backlog=1024, max_size=4096) as server:
        print(f"port {server.sockets[0].getsockname()[1]}", flush=True)
        t0, i = time.monotonic(), 0
        while True:
            i += 1
            await asyncio.sleep(max(0.0, t0 + i / fps - time.monotonic()))
            group.publish(Pose(seq=i - 1, t=i / fps, sent=time.time(), frame=i, stream=1,
                               positions=rng.standard_normal((21, 3)).astype(np.float32),
                               rotations=rng.standard_normal((19, 4)).astype(np.float32)))
            if i % (fps * 5) == 0:
                print(json.dumps({"sent": stats.frames_sent, "dropped": stats.frames_dropped}), flush=True)


def run_variant(name: str, repo: Path, loop: str, args: argparse.Namespace, viewers: int) -> dict[str, Any]:
    env = dict(os.environ, PYTHONUNBUFFERED="1", CHOREOGRAPH_EVENT_LOOP=loop,
               PYTHONPATH=os.pathsep.join([str(repo), *filter(None, [os.environ.get("PYTHONPATH")])]))
    srv = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--serve", "--fps", str(args.fps)],
                           cwd=repo, env=env, stdout=subprocess.PIPE, text=True)
    assert srv.stdout is not None
    port = int(srv.stdout.readline().split()[1])
    url = f"ws://127.0.0.1:{port}/poses?fps={args.fps}"
    sizes = [viewers // args.loadgen_procs + (1 if i < viewers % args.loadgen_procs else 0)
             for i in range(args.loadgen_procs)]
    gens = [subprocess.Popen([sys.executable, str(HERE / "bench_broker.py"), "--loadgen", url, "--n", str(k),
                              "--seconds", str(args.seconds)], cwd=REPO, stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
            for k in sizes if k]
    try:
        ready = sum(json.loads(g.stdout.readline())["ready"] for g in gens)  # type: ignore[union-attr]
        time.sleep(1.0)  # let every viewer settle into the steady state
        (u0, k0), g0, w0 = cpu_split(srv.pid), [cpu_s(g.pid) for g in gens], time.monotonic()
        for g in gens:
            g.stdin.write("go\n")  # type: ignore[union-attr]
            g.stdin.flush()  # type: ignore[union-attr]
        results = [json.loads(g.stdout.readline()) for g in gens]  # type: ignore[union-attr]
        wall = time.monotonic() - w0
        u1, k1 = cpu_split(srv.pid)
        user, system = u1 - u0, k1 - k0
        cpu = user + system
        gcpu = [round(100 * (cpu_s(g.pid) - c) / wall, 1) for g, c in zip(gens, g0, strict=True)]
    finally:
        for g in gens:
            try:
                g.stdin.write("bye\n")  # type: ignore[union-attr]
                g.stdin.flush()  # type: ignore[union-attr]
            except OSError:
                pass
        for g in gens:
            try:
                g.wait(timeout=20)
            except subprocess.TimeoutExpired:
                g.kill()
        srv.terminate()
        srv.wait()
    frames = sum(sum(r["hist"].values()) for r in results)
    return {"variant": name, "event_loop": loop, "viewers": viewers, "connected": ready, "fps": args.fps,
            "seconds": round(wall, 2), "frames_received": frames,
            "frames_expected": int(ready * args.fps * args.seconds), "missed": sum(r["missed"] for r in results),
            "server_cpu_percent": round(100 * cpu / wall, 1),
            "server_us_per_viewer_frame": round(1e6 * cpu / max(1, frames), 2),
            "server_user_us_per_viewer_frame": round(1e6 * user / max(1, frames), 2),
            "server_system_us_per_viewer_frame": round(1e6 * system / max(1, frames), 2), "loadgen_cpu_percent": gcpu}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--viewers", type=int, nargs="+", default=[1000, 3000])
    ap.add_argument("--fps", type=int, default=30)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--loadgen-procs", type=int, default=2)
    ap.add_argument("--runs", type=int, default=1, help="runs of each variant (medians reported)")
    ap.add_argument("--baseline-repo", type=Path, default=None)
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve:
        sys.path.insert(0, os.getcwd())  # the checkout under test (its stream.net.fanout)
        if os.environ.get("CHOREOGRAPH_EVENT_LOOP") == "uvloop":
            import uvloop

            uvloop.run(serve(args.fps))
        else:
            asyncio.run(serve(args.fps))
        return 0
    variants = [("this checkout, asyncio", REPO, "asyncio")]
    try:
        import uvloop  # noqa: F401

        variants.append(("this checkout, uvloop", REPO, "uvloop"))
    except ImportError:
        log("uvloop is not installed: asyncio only (pip install .[fast])")
    if args.baseline_repo is not None:
        variants.insert(0, (f"baseline {args.baseline_repo.name}, asyncio", args.baseline_repo.resolve(), "asyncio"))
    env = {"machine": platform.node(), "cpus": os.cpu_count(), "loadgen_procs": args.loadgen_procs}
    for n in args.viewers:
        for name, repo, loop in variants:
            rows = []
            for r in range(args.runs):
                log(f"{n} viewers, {name}, run {r + 1}/{args.runs}")
                rows.append(run_variant(name, repo, loop, args, n))
            rows.sort(key=lambda x: x["server_us_per_viewer_frame"])
            med = rows[len(rows) // 2]
            emit(bench="fanout_cpu", **med, runs_us_per_viewer_frame=[x["server_us_per_viewer_frame"] for x in rows],
                 loadavg=float(Path("/proc/loadavg").read_text().split()[0]), **env)
    return 0


if __name__ == "__main__":
    sys.exit(main())
