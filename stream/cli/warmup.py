"""`choreograph warm-up`: compile the numba kernels and build the clip-index cache once (at install time).

A first `choreograph serve` does the same work itself, with the kernels compiled in a second process beside
the loading (``start_kernels``); a packager runs `choreograph warm-up` after installing instead, so that the
first start is as fast as any other."""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import logging
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)
ENGINE_DIR = Path(__file__).resolve().parents[2] / "engine"
Report = Callable[[str, str, "float | None"], None]
"""``report(phase, detail, fraction)``: what a start-up step is doing (fraction 0..1 when known)."""


def kernels_key() -> str:
    """What the compiled kernels depend on: the engine's sources, numba's, librosa's and Python's versions."""
    h = hashlib.sha256(sys.version.encode())
    for dist in ("numba", "llvmlite", "librosa", "numpy"):
        try:
            h.update(f"|{dist}={metadata.version(dist)}".encode())
        except metadata.PackageNotFoundError:
            h.update(f"|{dist}=none".encode())
    for p in sorted(ENGINE_DIR.rglob("*.py")):
        h.update(p.relative_to(ENGINE_DIR).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:20]


def _marker() -> Path:
    from ..storage.fileio import cache_dir

    return cache_dir() / f"kernels-{kernels_key()}.ok"


def kernels_ready() -> bool:
    """Whether this installation's numba kernels were compiled (by `warm-up` or an earlier start)."""
    try:
        return _marker().is_file()
    except OSError:
        return False


def mark_kernels() -> None:
    try:
        m = _marker()
        m.parent.mkdir(parents=True, exist_ok=True)
        m.write_text(f"compiled {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
    except OSError as exc:
        log.warning("could not mark the kernels as compiled (%s)", exc)


def compile_kernels(library: str | Path | None = None, models: str | Path | None = None) -> float:
    """Run the per-hop path once on the library with stand-in clip features (no model pass over the clips):
    numba compiles every kernel the server calls, or loads it from its on-disk cache. Returns seconds."""
    import numpy as np

    from ..storage.libfile import DEFAULT_LIBRARY, load_library
    from ..storage.loader import Loaded, limit_blas_threads
    from ..storage.model_io import DEFAULT_MODELS, load_music_models

    t0 = time.monotonic()
    from engine.choreography.choreographer import EngineConfig
    from engine.choreography.clipindex import ClipIndex
    from engine.choreography.live import warm_up

    from ..net.server import library_rig

    lp, mp = Path(library) if library else DEFAULT_LIBRARY, Path(models) if models else DEFAULT_MODELS
    lib, bundle = load_library(lp), load_music_models(mp)
    limit_blas_threads(1)
    rng = np.random.default_rng(0)
    c = lib.n_clips
    stand_in = (rng.standard_normal((c, bundle.style_cfg.style_dim)).astype(np.float32),
                rng.random((c, lib.rates.clip_frames)).astype(np.float32))
    loaded = Loaded(lib, bundle, ClipIndex.build(lib, bundle, stand_in), lp, mp, 0.0)
    warm_up(loaded.choreographer(EngineConfig()), lib.rates, 3, library_rig(loaded))
    mark_kernels()
    return time.monotonic() - t0


def compile_beats() -> float:
    """The causal beat tracker's kernels (engine.music.beatcore: most of the compile time, about 11 s on one free
    core) and the listener's kernels (engine.music.listencore, about 10 s) on synthetic clicks, through the
    calls the per-hop path makes. Returns seconds."""
    import numpy as np

    from engine.config import RATES
    from engine.music.beattrack import BeatTracker, window_cue
    from engine.music.listen_features import ListenFeatures
    from engine.music.listencore import smooth
    from engine.music.streaming import node_music_beats

    t0 = time.monotonic()
    r = RATES
    rng = np.random.default_rng(0)
    mel = rng.normal(-60.0, 3.0, (8 * r.mel_fps, r.n_mels)).astype(np.float32)
    mel[:: r.mel_fps // 2] += 30.0  # 120 bpm onsets
    tracker = BeatTracker(r)
    for t in range(4):
        tracker.feed(mel[(t + 3) * r.mel_fps if t else 0: (t + 4) * r.mel_fps])
        cue = window_cue(tracker, t, r, None if t < 3 else tracker.n_frames)
        node_music_beats(cue, t, r, None)
        _ = tracker.offbeat_chain, tracker.last_change, tracker.phase_evidence, tracker.bpm, tracker.clarity
    ListenFeatures(r).feed(mel)
    post = np.empty((2, 4))
    smooth(np.full((4, 4), 0.25), np.ones((2, 4)), np.full((2, 4), 0.25), post)  # the listener's HMM smoother
    return time.monotonic() - t0


def compile_warp() -> float:
    """The warper's kernels (engine.choreography.dtw, about 3 s) with the engine's settings. Returns seconds."""
    import numpy as np

    from engine.choreography.dtw import warp_batch
    from engine.config import EngineConfig

    t0 = time.monotonic()
    rng = np.random.default_rng(0)
    warp_batch(rng.random(80), rng.random((4, 160)).astype(np.float32), EngineConfig(), np.full(4, 2.0))
    return time.monotonic() - t0


def compile_first() -> float:
    """What a first `serve` needs compiled before it streams: the warper in a third process beside the beat
    tracker here (the two families share no kernel, so neither process writes a cache entry the other one reads
    or writes); anything the two missed, the server's warm-up compiles, and the server marks the kernels compiled
    once it warmed up. Returns seconds."""
    t0 = time.monotonic()
    warp = subprocess.Popen([sys.executable, "-m", "stream.cli.warmup", "--warp-only"], cwd=str(ENGINE_DIR.parent),
                            stdin=subprocess.DEVNULL)  # its stdout is ours: it says when it is done
    try:
        compile_beats()
        _said("the beat tracker and the listener")
    finally:
        if warp.wait() != 0:
            log.warning("compiling the warper's kernels failed (exit %s): the warm-up compiles them", warp.returncode)
    return time.monotonic() - t0


FAMILIES = 2
"""What ``compile_first`` compiles, each family saying so on stdout when done: the beat tracker, the warper."""


def _said(what: str) -> None:
    print(f"compiled {what}", flush=True)  # a short line: the two processes' lines never mix in the pipe


class KernelJob:
    """The kernels being compiled in a second process (``start_kernels``), so the loading goes on beside it;
    ``done`` collects what it said it compiled (a thread reads its stdout)."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.t0 = time.monotonic()
        self.done: list[str] = []
        self._lock = threading.Lock()
        self._ended = False  # its stdout closed (it exited)
        self._wake: tuple[asyncio.AbstractEventLoop, asyncio.Event] | None = None  # set by ``wait``
        self._reader = threading.Thread(target=self._read, name="kernel-job", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout or ():
            if line.startswith("compiled "):
                with self._lock:
                    self.done.append(line[len("compiled "):].strip())
                self._notify()
        with self._lock:
            self._ended = True
        self._notify()

    def _notify(self) -> None:
        """Wake ``wait`` (from the reader thread)."""
        with self._lock:
            wake = self._wake
        if wake is not None:
            try:
                wake[0].call_soon_threadsafe(wake[1].set)
            except RuntimeError:  # the loop closed: nobody waits any more
                pass

    async def wait(self, report: Report | None = None) -> bool:
        """Wait for it, telling ``report`` each family it compiled; True when it compiled everything (else the
        warm-up compiles what is missing)."""
        event = asyncio.Event()
        with self._lock:
            self._wake = (asyncio.get_running_loop(), event)
        told = 0
        while True:
            with self._lock:
                done, ended = list(self.done), self._ended
                event.clear()  # a line read after this sets it again
            if report is not None and told < len(done):
                told = len(done)
                report("compiling numba kernels in a second process", f"{', '.join(done)} ({told}/{FAMILIES})",
                       told / FAMILIES)
            if ended:
                break
            await event.wait()
        rc = await asyncio.to_thread(self.proc.wait)
        if rc != 0:
            log.warning("compiling the kernels in a second process failed (exit %s): the warm-up compiles them", rc)
        return rc == 0


def start_kernels(library: str | None, models: str | None) -> KernelJob | None:
    """A second process compiling the kernels when this installation has not compiled them yet, else None.

    Only that process compiles (this one waits for it before its warm-up): two processes compiling the same
    kernel at once can leave a corrupt cache entry."""
    if kernels_ready():
        return None
    cmd = [sys.executable, "-m", "stream.cli.warmup", "--first-kernels"]
    cmd += ["--library", library] if library else []
    cmd += ["--models", models] if models else []
    proc = subprocess.Popen(cmd, cwd=str(ENGINE_DIR.parent), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            text=True)
    return KernelJob(proc)


def add_parser(sub: Any) -> None:
    w = sub.add_parser("warm-up", help="compile the numba kernels and build the clip-index cache (install time)",
                       description="Do once what a first `choreograph serve` or `dance` would: compile the numba "
                                   "kernels (cached beside the sources or in NUMBA_CACHE_DIR) and compute the "
                                   "per-clip features of the library (cached in $CHOREOGRAPH_CACHE, else "
                                   "~/.cache/choreograph). Packagers run it after installing.")
    w.add_argument("--library", metavar="LIB", help="library file (default: the embedded default library)")
    w.add_argument("--models", metavar="DIR", help="model folder (default: the embedded models)")
    w.set_defaults(func=run_warm_up)


def run_warm_up(args: argparse.Namespace) -> int:
    from ..storage.loader import load_all
    from .progress import StepPrinter

    say = StepPrinter("choreograph warm-up")
    t0 = time.monotonic()
    say("compiling numba kernels", "" if not kernels_ready() else "already compiled: loading them", None)
    k = compile_first() + compile_kernels(args.library, args.models)  # the first two families side by side
    say.done(f"kernels ready in {k:.1f} s")
    loaded = load_all(args.library, args.models, report=say)
    say.done(f"clip index of {loaded.index.n_clips} clips ready")
    print(f"choreograph warm-up: done in {time.monotonic() - t0:.1f} s", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m stream.cli.warmup --kernels-only``: the second process of a first start."""
    p = argparse.ArgumentParser(prog="python -m stream.cli.warmup")
    p.add_argument("--kernels-only", action="store_true", help="every kernel, through the whole per-hop path")
    p.add_argument("--first-kernels", action="store_true", help="the beat tracker's and the warper's (serve)")
    p.add_argument("--warp-only", action="store_true", help="the warper's")
    p.add_argument("--library")
    p.add_argument("--models")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.warp_only:
        compile_warp()
        _said("the warper")
        return 0
    if args.first_kernels:
        compile_first()
        return 0
    if args.kernels_only:
        compile_kernels(args.library, args.models)
        return 0
    return run_warm_up(args)


if __name__ == "__main__":
    sys.exit(main())
