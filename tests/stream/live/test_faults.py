"""Faults: an engine hop that fails, a microphone that vanishes and returns, corrupt model or library files,
and SIGTERM while the engine works."""

from __future__ import annotations

import asyncio
import logging
import os
import shutil
import signal
import socket
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import soundfile as sf
from conftest import collect, serve_poses_url
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from engine.choreography.choreographer import Choreographer, EngineConfig
from engine.choreography.dance import n_output_frames
from engine.choreography.hops import HopScheduler
from engine.choreography.live import LiveDancer, NodeFrames
from engine.config import FULL_LATENCY_S
from engine.errors import InputError
from engine.motion.bones import BoneSolver
from engine.wire import Hello, Pose, Status, from_wire
from stream.live.clock import Clock
from stream.live.sources import MicSource, ReplaySource
from stream.net.config import ServerConfig
from stream.net.server import ChoreoServer, library_rig

REPO = Path(__file__).resolve().parents[3]
SR = 24_000


# ----------------------------------------------------------------------------- a failing engine hop
def fail_steps(monkeypatch: pytest.MonkeyPatch, seconds: set[int], how: str = "raise") -> set[int]:
    """Make Choreographer.step fail once on each of the given seconds of a stream: ``raise``, or ``nan``:
    return non-finite positions and leave the engine's state poisoned, as a model gone NaN would."""
    real = Choreographer.step
    pending = set(seconds)

    def step(self: Choreographer, mel_window: np.ndarray, target: np.ndarray | None = None) -> Any:
        t = self.t
        if t in pending and how == "raise":
            pending.discard(t)
            raise RuntimeError("injected engine failure")
        node = real(self, mel_window, target)
        if t in pending:
            pending.discard(t)
            assert self._prev is not None
            self._prev.last_local[:] = np.nan
            node.world = node.world * np.nan
        return node

    monkeypatch.setattr(Choreographer, "step", step)
    return pending


def run_dancer(dancer: LiveDancer, audio: np.ndarray) -> list[NodeFrames]:
    """The server's hop path without sockets (as ``dance_live``), on a given dancer."""
    nodes = list(dancer.begin().nodes)
    sched = HopScheduler()
    for hop in [*sched.feed(audio), sched.finish()]:
        nodes += dancer.hop(hop).nodes
    return nodes


def world_of(nodes: list[NodeFrames]) -> np.ndarray:
    return np.concatenate([n.world for n in nodes])


def steps(world: np.ndarray) -> np.ndarray:
    """Metres moved per 20-fps frame, mean over joints."""
    return np.linalg.norm(np.diff(world, axis=0), axis=2).mean(axis=1)


@pytest.fixture(scope="module")
def reference(server_loaded, server_song) -> list[NodeFrames]:
    """The 12-s song at full latency, k=64, nothing failing."""
    return run_dancer(LiveDancer(server_loaded.choreographer(EngineConfig(k=64)), FULL_LATENCY_S), server_song)


@pytest.mark.parametrize("how", ["raise", "nan"])
def test_a_failed_engine_second_is_held_and_the_stream_goes_on(server_loaded, server_song, reference, monkeypatch,
                                                               caplog, how):
    dancer = LiveDancer(server_loaded.choreographer(EngineConfig(k=64)), FULL_LATENCY_S)
    fail_steps(monkeypatch, {3}, how)
    with caplog.at_level(logging.ERROR, "engine.choreography.live"):
        nodes = run_dancer(dancer, server_song)
    assert [n.t for n in nodes] == list(range(12))  # no second lost
    assert all(np.array_equal(a.world, b.world) for a, b in zip(nodes[:3], reference[:3], strict=True))
    held = nodes[3].world
    assert np.all(held == nodes[2].world[-1]) and nodes[3].beats.size == 0 and nodes[3].music_beats.size == 0
    world = world_of(nodes)
    assert np.isfinite(world).all()
    ref_steps = steps(world_of(reference))
    got = steps(world)
    assert got[59] == 0.0 and got[79] <= ref_steps.max()  # into and out of the held second: continuous
    assert all(np.ptp(n.world, axis=0).max() > 1e-3 for n in nodes[4:])  # later seconds dance again
    assert dancer.failures == 1 and dancer.held == 1
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and errors[0].exc_info is not None and "second 3" in errors[0].getMessage()


def test_a_stream_that_fails_on_its_first_node_stands_in_the_rest_pose(server_loaded, server_song, monkeypatch):
    rig = library_rig(server_loaded)
    dancer = LiveDancer(server_loaded.choreographer(EngineConfig(k=64)), 0.0, rig=rig)
    fail_steps(monkeypatch, {0})
    nodes = run_dancer(dancer, server_song[: 6 * SR])
    rest = dancer.rest_pose()
    assert rest.shape == (21, 3) and np.isfinite(rest).all() and rest[:, 1].min() > -0.5
    assert np.all(nodes[0].world == rest)
    rot = nodes[0].rotations
    assert rot is not None and rot.shape == (20, len(rig.bone_names), 4) and np.isfinite(rot).all()
    assert np.allclose(np.linalg.norm(rot, axis=-1), 1.0, atol=1e-5)
    assert np.isfinite(world_of(nodes)).all() and np.ptp(nodes[1].world, axis=0).max() > 1e-3
    assert dancer.held == 1


def test_repeated_failures_log_the_traceback_once_then_one_line_each(server_loaded, server_song, monkeypatch, caplog):
    dancer = LiveDancer(server_loaded.choreographer(EngineConfig(k=64)), 0.0)
    fail_steps(monkeypatch, {2, 3, 7})
    with caplog.at_level(logging.ERROR, "engine.choreography.live"):
        nodes = run_dancer(dancer, server_song[: 9 * SR])
    assert [n.t for n in nodes] == list(range(len(nodes))) and len(nodes) >= 9 and np.isfinite(world_of(nodes)).all()
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert [r.exc_info is not None for r in errors] == [True, False, False]
    assert "3 failures in this stream" in errors[-1].getMessage()
    assert np.all(nodes[3].world == nodes[1].world[-1])  # two held seconds in a row hold the same pose


def test_a_failing_beat_tracker_or_rotation_solve_loses_only_that_part(server_loaded, server_song, reference,
                                                                      monkeypatch):
    import engine.choreography.live as live

    rig = library_rig(server_loaded)
    chor = server_loaded.choreographer(EngineConfig(k=64))
    on_rig = run_dancer(LiveDancer(chor, FULL_LATENCY_S, rig=rig), server_song)
    real_beats, real_solve = live.node_music_beats, BoneSolver.__call__
    count = {"beats": 0, "solve": 0}

    def beats(*args: Any, **kw: Any) -> np.ndarray:
        count["beats"] += 1
        if count["beats"] == 5:
            raise ValueError("injected beat-tracker failure")
        return real_beats(*args, **kw)

    def solve(self: BoneSolver, world: np.ndarray) -> np.ndarray:
        count["solve"] += 1
        if count["solve"] == 7:
            raise FloatingPointError("injected rotation failure")
        return real_solve(self, world)

    monkeypatch.setattr(live, "node_music_beats", beats)
    monkeypatch.setattr(BoneSolver, "__call__", solve)
    dancer = LiveDancer(server_loaded.choreographer(EngineConfig(k=64)), FULL_LATENCY_S, rig=rig)
    nodes = run_dancer(dancer, server_song)
    # the dance itself is untouched: every second as without the failures (on the rig), but the one whose
    # rotations failed streams its blended pose as it is (not put on the rig: as a dancer without a rig does)
    assert len(nodes) == len(on_rig) == len(reference)
    differ = [i for i, (n, r) in enumerate(zip(nodes, on_rig, strict=True)) if not np.array_equal(n.world, r.world)]
    assert differ == [6], differ
    assert np.array_equal(nodes[6].world, reference[6].world)
    assert nodes[4].music_beats.size == 0 and reference[4].music_beats.size > 0
    assert nodes[6].rotations is not None and nodes[5].rotations is not None
    assert np.all(nodes[6].rotations == nodes[5].rotations[-1])  # held rotations for that second
    assert dancer.failures == 2 and dancer.held == 0


@pytest.mark.slow
async def test_the_server_loses_no_second_when_a_step_or_a_whole_hop_fails(server_loaded, server_song, monkeypatch,
                                                                           timeout):
    fail_steps(monkeypatch, {4})
    real_hop = LiveDancer.hop

    def hop(self: LiveDancer, h: Any) -> Any:
        if h.index == 7 and not h.last:
            raise RuntimeError("injected hop failure")  # outside the per-second guard: the pipeline recovers
        return real_hop(self, h)

    monkeypatch.setattr(LiveDancer, "hop", hop)
    clock = Clock(20.0)
    server = ChoreoServer(server_loaded, EngineConfig(k=64), ServerConfig(port=0, warm_up=False, queue_frames=4096),
                          clock)
    await server.start()
    try:
        client = asyncio.create_task(collect(server.url("/poses?fps=60")))
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        server.play(ReplaySource(server_song, clock))
        msgs = await asyncio.wait_for(client, 3 * timeout)
        dancer = server.default.pipeline.dancer
    finally:
        await server.stop()
    ps = [m for m in msgs if isinstance(m, Pose)]
    assert len(ps) == n_output_frames(12.0, 60) and [p.frame for p in ps] == list(range(720))
    assert np.all(np.diff([p.seq for p in ps]) == 1)
    assert all(np.isfinite(p.positions).all() and np.isfinite(p.rotations).all() for p in ps)
    assert [m.state for m in msgs if isinstance(m, Status)] == ["started", "ended"]
    world = np.stack([p.positions for p in ps])
    for second in (4, 8):  # the failed step, and the node due after the failed hop (latency 0)
        assert np.allclose(world[60 * second: 60 * second + 60], world[60 * second], rtol=0, atol=1e-6)  # held
    assert dancer.held == 2


# ----------------------------------------------------------------------------- a microphone that vanishes
class RecordingSink:
    """An AudioSink that records what it is told and wakes waiters on every call."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, Any]] = []
        self._changed = asyncio.Event()

    async def begin(self, kind: str, sample_rate: int, channels: int, name: str = "",
                    expected_s: float | None = None) -> int:
        self.calls.append(("begin", sample_rate))
        self._changed.set()
        return len(self.calls)

    async def feed(self, block: np.ndarray) -> None:
        self.calls.append(("feed", float(block[0, 0])))
        self._changed.set()

    async def end(self, lost: bool = False, detail: str = "") -> None:
        self.calls.append(("end", lost))
        self._changed.set()

    async def until(self, pred: Callable[[list[tuple[str, Any]]], bool]) -> None:
        while not pred(self.calls):
            self._changed.clear()
            await self._changed.wait()


class FakeDevice:
    """A scripted PortAudio: each open takes the next step of ``script``: ``"raise"`` (the factory raises, as
    PortAudio does for a missing device), ``"start-fails"`` (start raises), or a number n: n blocks whose
    samples are the attempt's number, delivered from a thread, then the callback stops (the device was
    unplugged)."""

    def __init__(self, script: list[str | int]) -> None:
        self.script = list(script)
        self.streams: list[FakeStream] = []
        self.attempts = 0
        self.tried = asyncio.Event()

    async def until_attempts(self, n: int) -> None:
        while self.attempts < n:
            self.tried.clear()
            await self.tried.wait()

    def __call__(self, **kw: Any) -> FakeStream:
        self.attempts += 1
        self.tried.set()
        step = self.script.pop(0) if self.script else 0
        if step == "raise":
            raise OSError("PortAudioError: Error querying device -1 [PaErrorCode -9996]")
        stream = FakeStream(self, step, **kw)
        self.streams.append(stream)
        return stream


class FakeStream:
    def __init__(self, dev: FakeDevice, step: str | int, *, callback: Any, blocksize: int, channels: int,
                 **_: Any) -> None:
        self.step, self.callback, self.n, self.channels = step, callback, blocksize, channels
        self.value = float(dev.attempts)
        self.closed = False
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        for _ in range(int(self.step)):
            self.callback(np.full((self.n, self.channels), self.value, np.float32), self.n, None, None)

    def start(self) -> None:
        if self.step == "start-fails":
            raise OSError("PortAudioError: Error starting stream: Device unavailable [PaErrorCode -9985]")
        self.thread.start()

    def stop(self) -> None:
        if self.thread.is_alive() or self.thread.ident is not None:
            self.thread.join()

    def close(self) -> None:
        self.closed = True


async def test_a_vanishing_microphone_is_lost_then_reopened_with_back_off(timeout, caplog):
    dev = FakeDevice([3, "raise", "raise", "raise", "start-fails", 2])
    sink = RecordingSink()
    mic = MicSource(sample_rate=16_000, channels=1, block_s=0.01, lost_after_s=0.2, stream_factory=dev,
                    retry_s=0.01, retry_max_s=0.04)
    with caplog.at_level(logging.WARNING, "stream.live.sources"):
        task = asyncio.create_task(mic.run(sink))
        await asyncio.wait_for(sink.until(lambda c: len([x for x in c if x[0] == "feed"]) == 5), 3 * timeout)
        mic.stop()
        await asyncio.wait_for(task, timeout)
    values = [3 * [1.0], 2 * [6.0]]  # the first stream, then the sixth attempt's (the one that worked)
    assert sink.calls == ([("begin", 16_000)] + [("feed", v) for v in values[0]] + [("end", True)]
                          + [("begin", 16_000)] + [("feed", v) for v in values[1]] + [("end", False)])
    assert dev.attempts == 6 and mic.opens == 2 and mic.failures == 5  # quiet once, 3 x raise, start failed
    assert mic.retry_delays == [0.01, 0.02, 0.04, 0.04, 0.04]  # doubling, bounded
    assert all(s.closed for s in dev.streams)  # including the one whose start failed
    assert any("re-opening" in r.getMessage() for r in caplog.records)


async def test_back_off_starts_again_from_the_shortest_delay_once_audio_flows(timeout):
    dev = FakeDevice([2, "raise", 2, "raise", 1])
    sink = RecordingSink()
    mic = MicSource(sample_rate=16_000, block_s=0.01, lost_after_s=0.2, stream_factory=dev, retry_s=0.01,
                    retry_max_s=1.0)
    task = asyncio.create_task(mic.run(sink))
    await asyncio.wait_for(sink.until(lambda c: len([x for x in c if x[0] == "begin"]) == 3), 3 * timeout)
    mic.stop()
    await asyncio.wait_for(task, timeout)
    assert mic.retry_delays == [0.01, 0.02, 0.01, 0.02]
    assert [c for c in sink.calls if c[0] != "feed"] == [("begin", 16_000), ("end", True)] * 2 + [
        ("begin", 16_000), ("end", False)]


async def test_stop_during_back_off_ends_at_once(timeout):
    dev = FakeDevice([1] + ["raise"] * 1000)
    sink = RecordingSink()
    mic = MicSource(sample_rate=16_000, block_s=0.01, lost_after_s=0.2, stream_factory=dev, retry_s=0.01,
                    retry_max_s=0.02)
    task = asyncio.create_task(mic.run(sink))
    await asyncio.wait_for(sink.until(lambda c: ("end", True) in c), timeout)
    await asyncio.wait_for(dev.until_attempts(4), timeout)  # three re-opens have failed
    mic.stop()
    await asyncio.wait_for(task, timeout)
    assert sink.calls == [("begin", 16_000), ("feed", 1.0), ("end", True)]
    assert len(mic.retry_delays) >= 3 and mic.opens == 1


async def test_a_microphone_that_cannot_open_at_all_fails_at_once():
    dev = FakeDevice(["raise"])
    with pytest.raises(InputError, match="cannot open input device 7"):
        await MicSource(device=7, sample_rate=16_000, stream_factory=dev).run(RecordingSink())
    with pytest.raises(InputError, match="unsupported channel count 9"):
        await MicSource(sample_rate=48_000, channels=9, stream_factory=FakeDevice([1])).run(RecordingSink())
    with pytest.raises(InputError, match="unsupported sample rate 4000"):
        await MicSource(sample_rate=4_000, stream_factory=FakeDevice([1])).run(RecordingSink())


# ----------------------------------------------------------------------------- corrupt model / library files
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _models(tmp_path: Path, src: Path, break_it: Callable[[Path], None]) -> Path:
    d = tmp_path / "models"
    d.mkdir()
    for name in ("style.pt", "tempo.pt"):
        shutil.copy(src / name, d / name)
    break_it(d)
    return d


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _garbage(p: Path) -> None:
    p.write_bytes(np.random.default_rng(0).bytes(4096))


BROKEN_MODELS: dict[str, Callable[[Path], None]] = {
    "truncated style.pt": lambda d: _truncate(d / "style.pt"),
    "garbage tempo.pt": lambda d: _garbage(d / "tempo.pt"),
    "empty style.pt": lambda d: (d / "style.pt").write_bytes(b""),
    "missing tempo.pt": lambda d: (d / "tempo.pt").unlink(),
    "swapped files": lambda d: [(d / "style.pt").rename(d / "x"), (d / "tempo.pt").rename(d / "style.pt"),
                                (d / "x").rename(d / "tempo.pt")],
}
BROKEN_LIBRARIES: dict[str, Callable[[Path], None]] = {
    "truncated library": _truncate,
    "garbage library": _garbage,
    "empty library": lambda p: p.write_bytes(b""),
    "a text file": lambda p: p.write_text("not a library\n"),
}


@pytest.fixture
def no_listening(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Records every attempt to open a listening socket through asyncio (the server's only way to bind)."""
    calls: list[Any] = []

    async def create_server(self: Any, *args: Any, **kw: Any) -> Any:
        calls.append((args, kw))
        raise AssertionError("the server tried to listen")

    monkeypatch.setattr(asyncio.base_events.BaseEventLoop, "create_server", create_server)
    return calls


def _serve_fails(argv: list[str], capsys: pytest.CaptureFixture[str], no_listening: list[Any], what: Path,
                 timeout: float) -> str:
    from stream.cli.main import main

    port = _free_port()
    rc = main(["serve", *argv, "--port", str(port)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and not no_listening
    assert len(err) == 1 and err[0].startswith("choreograph: error: ") and str(what) in err[0], err
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=timeout).close()
    return err[0]


@pytest.mark.parametrize("case", sorted(BROKEN_MODELS))
def test_serve_with_broken_models_exits_2_with_one_line_before_listening(server_loaded, tmp_path, capsys,
                                                                         no_listening, timeout, case):
    d = _models(tmp_path, server_loaded.models_path, BROKEN_MODELS[case])
    song = tmp_path / "song.wav"
    sf.write(song, np.zeros(SR, np.float32), SR)
    _serve_fails(["--replay", str(song), "--models", str(d)], capsys, no_listening, d, timeout)


@pytest.mark.parametrize("case", sorted(BROKEN_LIBRARIES))
def test_serve_with_a_broken_library_exits_2_with_one_line_before_listening(tmp_path, capsys, no_listening, timeout,
                                                                            case):
    from stream.storage.libfile import DEFAULT_LIBRARY

    lib = tmp_path / "library.npz"
    shutil.copy(DEFAULT_LIBRARY, lib)
    BROKEN_LIBRARIES[case](lib)
    _serve_fails(["--library", str(lib)], capsys, no_listening, lib, timeout)


def test_serve_with_a_broken_replay_file_exits_2_with_one_line_before_listening(tmp_path, capsys, no_listening,
                                                                                timeout):
    song = tmp_path / "song.ogg"
    _garbage(song)
    msg = _serve_fails(["--replay", str(song)], capsys, no_listening, song, timeout)
    assert "cannot decode audio" in msg


# ----------------------------------------------------------------------------- SIGTERM while the engine works
@pytest.mark.slow
async def test_sigterm_while_the_engine_works_closes_subscribers_with_1001_and_exits_0(server_loaded, server_song,
                                                                                      tmp_path, timeout):
    song = tmp_path / "song.wav"
    sf.write(song, server_song, SR, subtype="FLOAT")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # 50x: a hop arrives every 20 ms, so the engine thread is nearly always inside a hop when the signal lands
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "stream.cli", "serve", "--replay", str(song), "--loop", "--speed", "50", "--port", "0",
        "--models", str(server_loaded.models_path), "--k", "64", cwd=REPO, env=env,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    try:
        _, url = await serve_poses_url(proc.stdout, 6 * timeout)
        async with connect(url, compression=None) as ws:
            assert isinstance(from_wire(await asyncio.wait_for(ws.recv(), timeout)), Hello)
            n = 0
            while n < 40:  # well into the stream: the engine is busy
                n += isinstance(from_wire(await asyncio.wait_for(ws.recv(), timeout)), Pose)
            proc.send_signal(signal.SIGTERM)
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    await asyncio.wait_for(ws.recv(), timeout)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
        rc = await asyncio.wait_for(proc.wait(), 2 * timeout)
        out = (await proc.stdout.read()).decode()
        err = (await proc.stderr.read()).decode()
        assert rc == 0 and "stopped" in out and "SIGTERM" in err and "Traceback" not in err
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
