"""Soak the live server: hours of music, as fast as the engine takes it, with keeping-up subscribers; JSON lines out.

    .venv/bin/python bench/soak.py                      # two hours of music (a looped song), samples every 5 min
    .venv/bin/python bench/soak.py --minutes 10 --sample-minutes 1 --warmup-minutes 2

A real ChoreoServer (in this process, port 0, warmed up) dances a song looped to exactly --minutes of music.
The source feeds it as fast as the engine takes it: the hop queue is bounded, so awaiting ``feed`` is paced
by the engine. Subscribers at 20, 30 and 60 fps read every frame. Every --sample-minutes of music one JSON
line (``"event": "sample"``) gives: resident memory (VmRSS), the Dynamic Graph's size (candidate nodes the
choreographer holds, and the most any step chose among), drift (samples fed vs samples the server counted,
in samples), frames lost per subscriber (seq gaps and missing frame indices) and wall time. The last line
(``"event": "report"``) sums it up: RSS growth after the warm-up (target < 20 MB), the largest graph against
4K (K: clips per step), the largest drift, frames lost, wall time. Progress goes to stderr.

``run_soak`` is the whole soak as a coroutine; tests/stream/live/test_soak.py runs it for a few minutes of music.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import re
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from engine.choreography.choreographer import Choreographer, EngineConfig, Node  # noqa: E402
from engine.choreography.dance import n_output_frames  # noqa: E402
from engine.wire import Pose, Status, from_wire  # noqa: E402

SONG = REPO.parent / "shared" / "data" / "music" / "Kevin_MacLeod_-_Vibe_Ace.hq.ogg"
BUNDLED_SONG = REPO / "stream" / "assets" / "music" / "Kevin_MacLeod_-_Vibe_Ace.hq.ogg"
Emit = Callable[[dict[str, Any]], None]


def rss_mb() -> float:
    """This process's resident memory (VmRSS), MB."""
    m = re.search(r"VmRSS:\s+(\d+) kB", Path("/proc/self/status").read_text())
    return round(int(m.group(1)) / 1024, 2) if m else float("nan")


def graph_nodes(chor: Choreographer) -> int:
    """Candidate nodes the Dynamic Graph holds: K per live segment."""
    return chor.n_graph_nodes


@dataclass
class SoakConfig:
    """How long, how often to sample, and what the server runs."""

    minutes: float = 120.0  # of music
    sample_every_s: float = 300.0  # of music
    warmup_s: float = 600.0  # of music: RSS growth is counted from the first sample at or after this
    fps: tuple[int, ...] = (20, 30, 60)
    latency_s: float = 0.0
    block_s: float = 0.1  # source block length
    engine: EngineConfig = field(default_factory=EngineConfig)


class LoopSource:
    """A song looped to exactly ``total`` samples at the engine rate, fed as fast as the sink takes it; it
    announces its length (so every subscriber gets exactly round(D * fps) frames) and counts what it fed."""

    kind = "replay"
    path = None  # nothing to serve at the room's audio path
    loop = False
    overflows = 0
    failures = 0

    def __init__(self, song: np.ndarray, total: int, sample_rate: int, block: int) -> None:
        self.song = np.asarray(song, np.float32).reshape(-1)
        self.total, self.sample_rate, self.block = total, sample_rate, block
        self.fed = 0

    async def run(self, sink: Any) -> None:
        await sink.begin(self.kind, self.sample_rate, 1, "soak", self.total / self.sample_rate)
        i = 0
        while self.fed < self.total:
            n = min(self.block, self.total - self.fed, self.song.shape[0] - i)
            block = self.song[i: i + n]
            i = (i + n) % self.song.shape[0]
            self.fed += n  # counted before the sink takes it: the sink counts synchronously, before it awaits
            await sink.feed(block)
        await sink.end(detail="soak done")


class GraphProbe:
    """Wraps the choreographer's ``step`` and ``idle_step`` (they run in the engine thread): every step's candidate
    count (the nodes it chose among) and the candidate nodes the graph holds after it; the idle steps counted."""

    def __init__(self, chor: Choreographer) -> None:
        self.chor = chor
        self.k = chor.k
        self.steps = 0  # nodes chosen: dance steps and idle ones
        self.idle_steps = 0
        self.max_candidates = 0
        self.max_held = 0
        self.window_max = 0  # the most held since the last sample
        inner = chor.step

        def step(mel_window: np.ndarray, target: np.ndarray | None = None) -> Node:
            node = inner(mel_window, target)
            held = graph_nodes(chor)
            self.steps += 1
            self.max_candidates = max(self.max_candidates, node.candidates)
            self.max_held = max(self.max_held, held)
            self.window_max = max(self.window_max, held)
            return node

        chor.step = step  # type: ignore[method-assign,assignment]
        idle = chor.idle_step

        def idle_step() -> Node:  # a second the listener heard no music in: a node too, from the idle
            self.steps += 1
            self.idle_steps += 1
            return idle()

        chor.idle_step = idle_step  # type: ignore[method-assign]

    def take_window(self) -> int:
        m, self.window_max = self.window_max, 0
        return m


class Counter:
    """A subscriber that keeps up: decodes every message; counts frames, seq gaps, missing frame indices and
    frames whose t is not frame / fps; keeps the final status."""

    def __init__(self, url: str, fps: int, on_frame: Callable[[Pose], None] | None = None) -> None:
        self.url, self.fps, self.on_frame = url, fps, on_frame
        self.frames = 0
        self.seq_lost = 0
        self.frame_lost = 0
        self.bad_t = 0
        self.last: Pose | None = None
        self.final: Status | None = None
        self.ready = asyncio.Event()

    async def run(self) -> None:
        from websockets.asyncio.client import connect

        async with connect(self.url, compression=None, max_size=None) as ws:
            async for data in ws:
                msg = from_wire(data)
                self.ready.set()
                if isinstance(msg, Pose):
                    self._frame(msg)
                elif isinstance(msg, Status) and msg.state in ("ended", "lost"):
                    self.final = msg
                    return

    def _frame(self, p: Pose) -> None:
        prev = self.last
        first = 0 if prev is None else prev.frame + 1
        self.frame_lost += max(0, p.frame - first)
        if prev is not None:
            self.seq_lost += max(0, p.seq - prev.seq - 1)
        self.bad_t += p.t != p.frame / self.fps
        self.frames += 1
        self.last = p
        if self.on_frame is not None:
            self.on_frame(p)

    def lost(self, expected: int | None = None) -> int:
        """Frames missed so far: seq gaps or frame-index gaps (whichever says more), and at the end the
        frames never received."""
        missing = 0 if expected is None else max(0, expected - self.frames)
        return max(self.seq_lost, self.frame_lost) + missing


async def run_soak(loaded: Any, cfg: SoakConfig, song: np.ndarray, emit: Emit | None = None) -> dict[str, Any]:
    """Dance ``cfg.minutes`` of ``song`` (looped; mono at the engine rate) through a real ChoreoServer; returns
    the report (``emit`` gets each sample row as it is taken, and the report)."""
    from stream.live.clock import Clock
    from stream.net.config import ServerConfig
    from stream.net.server import ChoreoServer

    sr = loaded.library.rates.sample_rate
    total = int(round(cfg.minutes * 60 * sr))
    server = ChoreoServer(loaded, cfg.engine, ServerConfig(port=0, latency_s=cfg.latency_s), Clock(1.0))
    await server.start()
    probe = GraphProbe(server.default.chor)
    source = LoopSource(song, total, sr, max(1, int(round(cfg.block_s * sr))))
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    next_at = [cfg.sample_every_s]

    def sample(music_s: float, event: str = "sample") -> dict[str, Any]:
        p = server.default.pipeline
        s = p.current or p.playing
        drift = 0
        if s is not None and p.current is s:  # still being fed: what the server counted vs what was fed
            drift = max(abs(s.session.cutter.samples - source.fed), abs(round(s.music.received_s * sr) - source.fed))
        row = {"event": event, "music_s": round(music_s, 3), "wall_s": round(time.perf_counter() - t0, 2),
               "rss_mb": rss_mb(), "graph_nodes": graph_nodes(probe.chor), "graph_nodes_max": probe.take_window(),
               "candidates_max": probe.max_candidates, "limit_4k": 4 * probe.k, "drift_samples": drift,
               "fed_s": round(source.fed / sr, 3), "frames": {str(c.fps): c.frames for c in subs},
               "lost": {str(c.fps): c.lost() for c in subs}, "frames_dropped": server.health()["frames_dropped"]}
        rows.append(row)
        if emit is not None:
            emit(row)
        return row

    def on_frame(pose: Pose) -> None:
        if pose.t >= next_at[0]:
            next_at[0] += cfg.sample_every_s
            sample(pose.t)

    subs = [Counter(server.url(f"/poses?fps={f}"), f, on_frame if i == 0 else None) for i, f in enumerate(cfg.fps)]
    tasks = [asyncio.create_task(c.run()) for c in subs]
    try:
        await server.wait_subscribers(len(subs))
        rss_start = rss_mb()
        await server.play(source)
        await asyncio.gather(*tasks)
        end = subs[0].final
        duration = end.duration_s if end is not None and end.duration_s is not None else float("nan")
        sample(duration, "final")
        dancer = server.default.pipeline.dancer
        end_drift = max(abs(round(duration * sr) - source.fed), abs(dancer.samples - source.fed),
                        abs(source.fed - total))
        expected = {c.fps: n_output_frames(duration, c.fps) for c in subs}
        health = server.health()
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await server.stop()
    warm = [r for r in rows if r["music_s"] >= cfg.warmup_s] or rows[-1:]
    base = warm[0]["rss_mb"]
    report = {
        "event": "report", "minutes": cfg.minutes, "music_s": duration, "wall_s": round(time.perf_counter() - t0, 1),
        "speed_x": round(duration / max(1e-9, time.perf_counter() - t0), 2), "k": probe.k,
        "limit_4k": 4 * probe.k, "max_graph_nodes": probe.max_held, "max_candidates": probe.max_candidates,
        "steps": probe.steps, "idle_steps": probe.idle_steps,
        "max_drift_samples": max([end_drift, *(r["drift_samples"] for r in rows)]),
        "frames": {str(c.fps): c.frames for c in subs}, "frames_expected": {str(f): n for f, n in expected.items()},
        "frames_lost": {str(c.fps): c.lost(expected[c.fps]) for c in subs},
        "bad_t": {str(c.fps): c.bad_t for c in subs}, "final_states": [c.final.state if c.final else None
                                                                        for c in subs],
        "frames_dropped": health["frames_dropped"], "rss_start_mb": rss_start, "rss_warm_mb": base,
        "rss_warm_at_music_s": warm[0]["music_s"], "rss_max_after_warmup_mb": max(r["rss_mb"] for r in warm),
        "rss_growth_mb": round(max(r["rss_mb"] for r in warm) - base, 2),
        "rss_end_growth_mb": round(warm[-1]["rss_mb"] - base, 2), "samples": len(rows),
        "config": {**asdict(cfg), "engine": asdict(cfg.engine)},
    }
    if emit is not None:
        emit(report)
    return report


def _emit(row: dict[str, Any]) -> None:
    print(json.dumps(row), flush=True)
    if row["event"] != "report":
        print(f"[soak] {row['music_s'] / 60:7.1f} min of music, {row['wall_s']:8.1f} s, RSS {row['rss_mb']:.1f} MB, "
              f"graph {row['graph_nodes_max']}/{row['limit_4k']}, drift {row['drift_samples']}, "
              f"lost {row['lost']}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=120.0, help="minutes of music (default 120)")
    ap.add_argument("--sample-minutes", type=float, default=5.0, help="sample every N minutes of music (default 5)")
    ap.add_argument("--warmup-minutes", type=float, default=10.0,
                    help="RSS growth is counted from the first sample after N minutes of music (default 10)")
    ap.add_argument("--song", type=Path, default=None,
                    help=f"the song to loop (default {SONG.name} from ../shared/data/music, else the bundled one)")
    ap.add_argument("--library", type=Path, default=None, help="library file (default: the embedded library)")
    ap.add_argument("--models", type=Path, default=None, help="model folder (default: the embedded models)")
    ap.add_argument("--k", type=int, default=EngineConfig().k, help=f"clips per step (default {EngineConfig().k})")
    ap.add_argument("--latency", type=float, default=0.0, help="the server's latency in seconds (default 0: live)")
    args = ap.parse_args(argv)
    from stream.storage.audio_io import load_audio
    from stream.storage.loader import load_all

    song = args.song or (SONG if SONG.is_file() else BUNDLED_SONG)
    loaded = load_all(args.library, args.models)
    audio = load_audio(song, loaded.library.rates.sample_rate)
    cfg = SoakConfig(minutes=args.minutes, sample_every_s=args.sample_minutes * 60,
                     warmup_s=args.warmup_minutes * 60, latency_s=args.latency, engine=EngineConfig(k=args.k))
    sr = loaded.library.rates.sample_rate
    print(f"[soak] {args.minutes:g} min of music from {song.name} ({audio.shape[0] / sr:.1f} s, looped)",
          file=sys.stderr, flush=True)
    asyncio.run(run_soak(loaded, cfg, audio, _emit))
    return 0


if __name__ == "__main__":
    sys.exit(main())
