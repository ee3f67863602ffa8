"""Sources without a server: the microphone's lost/stop handling, `devices` without PortAudio, CLI arguments."""

from __future__ import annotations

import argparse
import asyncio
import builtins
import threading
from typing import Any

import numpy as np
import pytest

from engine.config import FULL_LATENCY_S
from engine.errors import InputError
from stream.cli.serve import latency_arg
from stream.live.sources import MicSource, import_sounddevice, input_devices


class RecordingSink:
    """An AudioSink that records what it is told."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, Any]] = []
        self.ended = asyncio.Event()

    async def begin(self, kind: str, sample_rate: int, channels: int, name: str = "",
                    expected_s: float | None = None) -> int:
        self.calls.append(("begin", (kind, sample_rate, channels)))
        return len(self.calls)

    async def feed(self, block: np.ndarray) -> None:
        self.calls.append(("feed", block.shape))

    async def end(self, lost: bool = False, detail: str = "") -> None:
        self.calls.append(("end", lost))
        self.ended.set()


class ThreeBlocks:
    """A fake input stream that delivers three blocks from a thread and then falls silent."""

    def __init__(self, *, callback: Any, blocksize: int, channels: int, **_: Any) -> None:
        self.callback, self.n, self.channels = callback, blocksize, channels
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        for _ in range(3):
            self.callback(np.zeros((self.n, self.channels), np.float32), self.n, None, None)

    def start(self) -> None:
        self.thread.start()

    def stop(self) -> None:
        self.thread.join()

    def close(self) -> None:
        pass


async def test_mic_that_goes_quiet_is_lost_and_stop_closes_the_device(timeout):
    sink = RecordingSink()
    mic = MicSource(sample_rate=16_000, channels=1, block_s=0.01, lost_after_s=0.2, stream_factory=ThreeBlocks)
    task = asyncio.create_task(mic.run(sink))
    await asyncio.wait_for(sink.ended.wait(), timeout)
    assert sink.calls == [("begin", ("mic", 16_000, 1))] + [("feed", (160, 1))] * 3 + [("end", True)]
    mic.stop()
    await asyncio.wait_for(task, timeout)
    assert sink.calls[-1] == ("end", True)  # nothing more: the lost stream was already ended


def test_missing_portaudio_names_the_os_package(monkeypatch):
    real_import = builtins.__import__

    def fake_import(name: str, *args: Any, **kw: Any) -> Any:
        if name == "sounddevice":
            raise OSError("PortAudio library not found")
        return real_import(name, *args, **kw)

    monkeypatch.delitem(__import__("sys").modules, "sounddevice", raising=False)
    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(InputError, match="libportaudio2"):
        import_sounddevice()
    with pytest.raises(InputError, match="libportaudio2"):
        input_devices()


def test_latency_argument():
    assert latency_arg("full") == FULL_LATENCY_S == 5.0
    assert latency_arg("0") == 0.0 and latency_arg("2.5") == 2.5
    for bad in ("-1", "soon", "nan", "inf"):
        with pytest.raises(argparse.ArgumentTypeError):
            latency_arg(bad)


def test_serve_devices_and_send_audio_are_registered():
    from stream.cli.main import build_parser

    p = build_parser()
    a = p.parse_args(["serve", "--replay", "x.ogg", "--speed", "4", "--loop", "--latency", "full", "--port", "0"])
    assert (a.replay, a.speed, a.loop, a.latency, a.port, a.host) == ("x.ogg", 4.0, True, 5.0, 0, "127.0.0.1")
    assert p.parse_args(["serve", "--mic"]).mic == ""
    assert p.parse_args(["serve", "--mic", "3"]).mic == "3"
    assert p.parse_args(["serve", "--ingest"]).ingest
    s = p.parse_args(["send-audio", "song.ogg", "ws://h:1/ingest"])
    assert (s.file, s.url, s.mic) == ("song.ogg", "ws://h:1/ingest", False)
    m = p.parse_args(["send-audio", "--mic", "ws://h:1/ingest"])
    assert m.mic and m.file is None and m.url == "ws://h:1/ingest"
    assert p.parse_args(["devices"]).func.__name__ == "run_devices"
    with pytest.raises(SystemExit):
        p.parse_args(["serve", "--mic", "--ingest"])


class _BusyTransport:
    def get_write_buffer_size(self) -> int:
        return 1 << 30  # always above the write limit: every frame must queue

    def is_closing(self) -> bool:
        return False


class _BusyConnection:
    transport = _BusyTransport()
    remote_address = ("test", 0)


async def test_subscriber_queue_keeps_the_latest_frames_and_counts_the_rest():
    from stream.net.fanout import FanoutStats, Subscriber

    stats = FanoutStats()
    sub = Subscriber(_BusyConnection(), 20, stats, queue_frames=3, stall_s=1e9)  # type: ignore[arg-type]
    for i in range(10):
        sub.offer(bytes([i]))
    assert [m for m, _ in sub.queue] == [b"\x07", b"\x08", b"\x09"]  # latest frames win
    assert sub.dropped == 7 and stats.frames_dropped == 7 and stats.frames_sent == 0


async def test_a_slow_subscriber_loses_frames_but_keeps_every_status_in_order():
    from stream.net.fanout import STATUS_KEEP, FanoutStats, Subscriber

    stats = FanoutStats()
    sub = Subscriber(_BusyConnection(), 20, stats, queue_frames=3, stall_s=1e9)  # type: ignore[arg-type]
    sub.offer(b"started", is_frame=False)
    for i in range(10):
        sub.offer(bytes([i]))
    sub.offer(b"ended", is_frame=False)
    sub.offer(b"\x0a")
    assert list(sub.queue) == [(b"started", False), (b"\x08", True), (b"\x09", True), (b"ended", False),
                               (b"\x0a", True)]
    assert sub.dropped == 8 and stats.frames_dropped == 8
    for i in range(2 * STATUS_KEEP):  # a flood of statuses stays bounded too: the oldest go
        sub.offer(bytes([100 + i]), is_frame=False)
    statuses = [m for m, f in sub.queue if not f]
    assert len(statuses) == STATUS_KEEP and statuses[-1] == bytes([100 + 2 * STATUS_KEEP - 1])
    assert [m for m, f in sub.queue if f] == [b"\x08", b"\x09", b"\x0a"] and sub.dropped == 8
