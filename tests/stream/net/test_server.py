"""The live server end to end: a real server on port 0, real WebSocket clients, a real song on a fast clock."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import numpy as np
import pytest
from conftest import http_get
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from engine.choreography.choreographer import EngineConfig
from engine.choreography.dance import n_output_frames
from engine.choreography.live import NodeFrames
from engine.choreography.timeline import Timeline
from engine.config import FULL_LATENCY_S
from engine.wire import Hello, Message, Pose, Status, from_wire
from stream.cli.dance import choreograph_audio
from stream.live.clock import Clock
from stream.live.sources import MicSource, ReplaySource
from stream.net.config import ServerConfig
from stream.net.publisher import WebSocketSink
from stream.net.server import ChoreoServer

pytestmark = pytest.mark.slow
RATE = 20.0  # the test clock runs 20x faster than real time


@pytest.fixture(scope="module")
def offline(server_loaded, server_song):
    """`choreograph dance` of the test song (the reference the full-latency stream must equal)."""
    return choreograph_audio(server_loaded, server_song, EngineConfig(), progress=False)


@asynccontextmanager
async def running(loaded, clock: Clock, **cfg: Any) -> AsyncIterator[ChoreoServer]:
    """A server on a free port (frames queue deeply: these tests check content, not dropping)."""
    cfg.setdefault("queue_frames", 4096)
    server = ChoreoServer(loaded, EngineConfig(), ServerConfig(port=0, **cfg), clock)
    await server.start()
    try:
        yield server
    finally:
        await server.stop()


async def collect(url: str, until: tuple[str, ...] = ("ended", "lost")) -> list[Message]:
    """Every message from a subscription until a status in ``until`` (or the close)."""
    out: list[Message] = []
    async with connect(url, compression=None, max_size=None) as ws:
        try:
            async for data in ws:
                msg = from_wire(data)
                out.append(msg)
                if isinstance(msg, Status) and msg.state in until:
                    break
        except ConnectionClosed:
            pass
    return out


def poses(msgs: list[Message]) -> list[Pose]:
    return [m for m in msgs if isinstance(m, Pose)]


def states(msgs: list[Message]) -> list[str]:
    return [m.state for m in msgs if isinstance(m, Status)]


def check_stream(msgs: list[Message], fps: int, duration_s: float, latency_s: float, rate: float,
                 fed_from: float) -> list[Pose]:
    """hello first; frames 0..n-1 at t = i / fps, consecutive seq; never sent before their music time.

    ``fed_from``: a Unix time taken before the audio source started. A source delivers the samples up to
    music time s no earlier than s / rate after it starts, and the music clock runs on from arrivals, so
    frame t may leave no earlier than fed_from + (t + latency) / rate, however slow the machine (a slow
    machine only makes frames later). 2 ms covers reading time.time() against the monotonic clock."""
    assert isinstance(msgs[0], Hello) and msgs[0].fps == fps
    ps = poses(msgs)
    assert len(ps) == n_output_frames(duration_s, fps)
    assert [p.frame for p in ps] == list(range(len(ps)))
    assert np.allclose([p.t for p in ps], np.arange(len(ps)) / fps)
    assert np.all(np.diff([p.t for p in ps]) > 0)
    assert np.all(np.diff([p.seq for p in ps]) == 1)  # nothing missed
    assert all(p.sent >= fed_from + (p.t + latency_s) / rate - 0.002 for p in ps)  # paced, never early
    assert states(msgs)[0] == "started" and states(msgs)[-1] == "ended"
    assert all(np.isfinite(p.positions).all() and p.positions.shape == (21, 3) for p in ps)
    return ps


async def test_full_latency_replay_streams_exactly_the_offline_dance(server_loaded, server_song, offline, timeout):
    clock = Clock(RATE)
    async with running(server_loaded, clock, latency_s=FULL_LATENCY_S) as server:
        clients = {f: asyncio.create_task(collect(server.url(f"/poses?fps={f}"))) for f in (20, 30, 60)}
        await asyncio.wait_for(server.wait_subscribers(3), timeout)
        fed_from = time.time()
        server.play(ReplaySource(server_song, clock))
        got = {f: await asyncio.wait_for(t, 3 * timeout) for f, t in clients.items()}
        health = server.health()
    hello = got[20][0]
    assert isinstance(hello, Hello)
    sk = server_loaded.library.skeleton
    assert hello.joint_names == sk.joint_names and hello.parents == sk.parents
    assert hello.rest_offsets.shape == (sk.n_joints, 3) and (hello.units, hello.up) == ("metres", "y")
    assert hello.latency_s == FULL_LATENCY_S
    duration = server_song.shape[0] / server_loaded.library.rates.sample_rate
    ps = {f: check_stream(got[f], f, duration, FULL_LATENCY_S, RATE, fed_from) for f in got}
    world20 = np.stack([p.positions for p in ps[20]])
    assert np.array_equal(world20, offline.world)  # identical to `choreograph dance`
    world60 = np.stack([p.positions for p in ps[60]])
    assert np.array_equal(world60[::3], offline.world)
    tl = Timeline()
    for nd in offline.nodes:
        tl.add(NodeFrames(nd.t, nd.world.astype(np.float32), np.asarray(nd.beats), 0))
    assert np.allclose(world60, np.stack([tl.sample(i, 60)[0] for i in range(world60.shape[0])]), atol=1e-6)
    ended = [m for m in got[30] if isinstance(m, Status) and m.state == "ended"][0]
    assert ended.duration_s == pytest.approx(duration)
    assert health["frames_dropped"] == 0 and health["predicted_mel_frames"] == 0 and health["hops"] >= 12


async def test_latency_zero_replay_with_health_and_metrics(server_loaded, server_song, timeout):
    clock = Clock(RATE)
    async with running(server_loaded, clock, latency_s=0.0) as server:
        code, headers, body = await http_get(server.port, "/healthz")
        assert code == 200 and headers["content-type"] == "application/json"
        assert json.loads(body)["state"] == "waiting"
        client = asyncio.create_task(collect(server.url("/poses?fps=30")))
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        fed_from = time.time()
        play = server.play(ReplaySource(server_song, clock))
        msgs = await asyncio.wait_for(client, 3 * timeout)
        await play
        code, _, body = await http_get(server.port, "/healthz")
        health = json.loads(body)
        code_m, headers_m, metrics = await http_get(server.port, "/metrics")
        assert (await http_get(server.port, "/poses?fps=25"))[0] == 400
        assert (await http_get(server.port, "/nothing"))[0] == 404
        assert (await http_get(server.port, "/ingest"))[0] == 403  # not started with ingest
    check_stream(msgs, 30, server_song.shape[0] / 24_000, 0.0, RATE, fed_from)
    assert code == 200 and health["state"] == "waiting" and health["streams"] == 1
    assert health["hop_compute_ms"]["p50_ms"] > 0 and health["hop_compute_ms"]["p99_ms"] >= health["hop_compute_ms"][
        "p50_ms"]
    assert health["predicted_mel_frames"] > 0  # at latency 0 the windows are predicted
    assert {"subscribers", "frames_dropped", "music_time_s", "frames_sent"} <= set(health)
    assert code_m == 200 and headers_m["content-type"].startswith("text/plain")
    assert 'choreograph_hop_compute_seconds{quantile="0.99"}' in metrics
    assert "choreograph_frames_dropped_total 0" in metrics and 'choreograph_subscribers{fps="30"}' in metrics


class FakeInputStream:
    """Stands in for sounddevice.InputStream: a thread calls the callback with 48 kHz stereo blocks."""

    def __init__(self, audio: np.ndarray, done: threading.Event, *, device, channels, samplerate, blocksize, dtype,
                 callback) -> None:
        assert channels == 2 and samplerate == 48_000 and dtype == "float32"
        self.audio, self.blocksize, self.callback, self.done = audio, blocksize, callback, done
        self.closed = False
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        for i in range(0, self.audio.shape[0], self.blocksize):
            block = self.audio[i: i + self.blocksize]
            self.callback(block, block.shape[0], None, None)
        self.done.set()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._thread.join()

    def close(self) -> None:
        self.closed = True


async def test_mic_path_with_a_fake_input_stream(server_loaded, server_song, timeout):
    import soxr

    up = soxr.resample(server_song, 24_000, 48_000).astype(np.float32)
    stereo = np.stack([up, 0.5 * up], axis=1)
    done = threading.Event()
    fakes: list[FakeInputStream] = []

    def factory(**kw: Any) -> FakeInputStream:
        fakes.append(FakeInputStream(stereo, done, **kw))
        return fakes[-1]

    mic = MicSource(sample_rate=48_000, channels=2, block_s=0.02, queue_blocks=100_000, stream_factory=factory)
    async with running(server_loaded, Clock(RATE), latency_s=FULL_LATENCY_S) as server:
        client = asyncio.create_task(collect(server.url("/poses?fps=20")))
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        play = server.play(mic)
        await asyncio.wait_for(asyncio.to_thread(done.wait), timeout)  # every block went through the callback
        mic.stop()  # finish after the blocks already handed over
        await asyncio.wait_for(play, timeout)
        msgs = await asyncio.wait_for(client, 3 * timeout)
        health = server.health()
    ended = [m for m in msgs if isinstance(m, Status) and m.state == "ended"][0]
    assert ended.duration_s is not None and ended.duration_s == pytest.approx(12.0, abs=2e-3)
    ps = poses(msgs)
    assert len(ps) == n_output_frames(ended.duration_s, 20)
    assert np.all(np.diff([p.t for p in ps]) > 0) and np.all(np.diff([p.seq for p in ps]) == 1)
    assert mic.overflows == 0 and health["audio_overflows"] == 0 and fakes[0].closed


async def test_mic_callback_counts_overflows_and_only_queues():
    mic = MicSource(queue_blocks=2)
    loop = asyncio.get_running_loop()
    mic._loop = loop
    overflow = type("Status", (), {"input_overflow": True})()
    block = np.zeros((4, 1), np.float32)
    threads = [threading.Thread(target=mic.callback, args=(block, 4, None, s)) for s in (None, overflow, None, None)]
    for t in threads:
        t.start()
        t.join()
    flushed = loop.create_future()
    loop.call_soon_threadsafe(flushed.set_result, None)  # runs after the callbacks' hand-overs
    await flushed
    assert len(mic._q) == 2 and mic.overflows == 3  # one flagged by PortAudio, two that found the queue full


class _SignallingSink(WebSocketSink):
    def __init__(self, url: str) -> None:
        super().__init__(url)
        self.begun = asyncio.Event()

    async def begin(self, *args: Any, **kw: Any) -> int:
        sid = await super().begin(*args, **kw)
        self.begun.set()
        return sid


async def test_ingest_end_to_end(server_loaded, server_song, offline, timeout):
    async with running(server_loaded, Clock(RATE), latency_s=FULL_LATENCY_S, ingest=True) as server:
        client = asyncio.create_task(collect(server.url("/poses?fps=20")))
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        sink = _SignallingSink(server.url("/ingest"))
        fed_from = time.time()
        publisher = asyncio.create_task(ReplaySource(server_song, Clock(RATE)).run(sink))
        await asyncio.wait_for(sink.begun.wait(), timeout)  # the first publisher is streaming
        async with connect(server.url("/ingest"), compression=None) as second:
            with pytest.raises(ConnectionClosed) as closed:
                await asyncio.wait_for(second.recv(), timeout)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1013
        await asyncio.wait_for(publisher, 3 * timeout)
        msgs = await asyncio.wait_for(client, 3 * timeout)
        assert server.default.gate is not None and server.default.gate.publishers_total == 1
    ps = check_stream(msgs, 20, server_song.shape[0] / 24_000, FULL_LATENCY_S, RATE, fed_from)
    assert np.array_equal(np.stack([p.positions for p in ps]), offline.world)


async def test_ingest_disconnect_without_end_is_lost(server_loaded, server_song, timeout):
    async with running(server_loaded, Clock(RATE), latency_s=0.0, ingest=True, warm_up=False) as server:
        client = asyncio.create_task(collect(server.url("/poses?fps=20")))
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        sink = WebSocketSink(server.url("/ingest"))
        await sink.begin("test", 24_000, 1)
        await sink.feed(server_song[: 3 * 24_000])
        await sink.end(lost=True)  # closes without sending `end`
        msgs = await asyncio.wait_for(client, 3 * timeout)
    assert states(msgs)[0] == "started" and states(msgs)[-1] == "lost"
    lost = [m for m in msgs if isinstance(m, Status) and m.state == "lost"][0]
    assert lost.duration_s == pytest.approx(3.0)
    assert len(poses(msgs)) >= n_output_frames(3.0, 20)


async def test_ingest_refused_without_ingest_mode(server_loaded, timeout):
    async with running(server_loaded, Clock(RATE), warm_up=False) as server:
        with pytest.raises(InvalidStatus) as exc:
            await asyncio.wait_for(connect(server.url("/ingest")), timeout)
    assert exc.value.response.status_code == 403


async def test_send_audio_command_publishes_a_file_at_latency_zero(server_loaded, server_song, tmp_path, timeout,
                                                                   capsys):
    import argparse

    import soundfile as sf

    from stream.cli import send_audio

    song = tmp_path / "song.wav"
    sf.write(song, server_song[: 4 * 24_000], 24_000, subtype="FLOAT")
    async with running(server_loaded, Clock(RATE), latency_s=0.0, ingest=True, warm_up=False) as server:
        client = asyncio.create_task(collect(server.url("/poses?fps=60")))
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        args = argparse.Namespace(file=str(song), mic=False, device=None, url=server.url("/ingest"), speed=RATE,
                                  token=None)
        fed_from = time.time()
        assert await asyncio.wait_for(send_audio._send(args), 3 * timeout) == 0
        msgs = await asyncio.wait_for(client, 3 * timeout)
    assert "sent 4.0 s of audio" in capsys.readouterr().out
    # the publisher announced the length, so even at latency 0 no frame goes past the end
    check_stream(msgs, 60, 4.0, 0.0, RATE, fed_from)


async def test_silence_and_sound_again_are_reported(server_loaded, server_song, timeout):
    sr = 24_000
    audio = np.concatenate([server_song[: 3 * sr], np.zeros(2 * sr, np.float32), server_song[3 * sr: 6 * sr]])
    clock = Clock(RATE)
    async with running(server_loaded, clock, latency_s=0.0, warm_up=False) as server:
        client = asyncio.create_task(collect(server.url("/poses?fps=20")))
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        server.play(ReplaySource(audio, clock))
        msgs = await asyncio.wait_for(client, 3 * timeout)
    st = [(m.state, m.t) for m in msgs if isinstance(m, Status)]
    assert [s for s, _ in st] == ["started", "silent", "playing", "ended"]
    # at the end of the first silent / sounding hop; at latency 0 the engine's hops end at k + 0.7 s (it takes the
    # node for second t at t - lead_s, lead_s 0.3 s): [3.7, 4.7) is the first silent one, [4.7, 5.7) sounds again
    assert st[1][1] == pytest.approx(4.7) and st[2][1] == pytest.approx(5.7)
    assert len(poses(msgs)) == 160


def test_the_server_hop_path_without_sockets_equals_the_offline_dance(server_loaded, server_song, offline):
    from engine.choreography.live import LiveDancer
    from engine.choreography.session import dance_live
    from stream.net.server import library_rig

    rig = library_rig(server_loaded)  # the server's rig: the offline dance is on it too
    world, nodes = dance_live(LiveDancer(server_loaded.choreographer(EngineConfig()), FULL_LATENCY_S, rig=rig,
                                         listener=server_loaded.listener), server_song)
    assert np.array_equal(world, offline.world) and all(n.predicted == 0 for n in nodes)
    live, nodes0 = dance_live(LiveDancer(server_loaded.choreographer(EngineConfig()), 0.0), server_song)
    assert live.shape == offline.world.shape and np.isfinite(live).all()
    assert nodes0[0].predicted == 240 and sum(n.predicted for n in nodes0) > 0


@pytest.mark.parametrize("latency", [0.0, FULL_LATENCY_S])
def test_a_long_stream_drops_old_mel_without_changing_the_dance(server_loaded, server_song, latency):
    from engine.choreography.live import LiveDancer
    from engine.choreography.session import dance_live

    audio = np.concatenate([server_song, server_song[::-1]])  # 24 s
    ref, _ = dance_live(LiveDancer(server_loaded.choreographer(EngineConfig(k=64)), latency, rebase_after_s=1e9), audio)
    chor = server_loaded.choreographer(EngineConfig(k=64))
    got, _ = dance_live(LiveDancer(chor, latency, rebase_after_s=13, keep_s=12), audio)
    assert np.array_equal(got, ref)
