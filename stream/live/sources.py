"""Audio sources: a file replayed as if live and a microphone; they (and the ingest gate) feed one AudioSink."""

from __future__ import annotations

import asyncio
import logging
from collections import deque
from collections.abc import AsyncGenerator, Callable
from contextlib import aclosing
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from engine.choreography.hops import check_format
from engine.config import RATES, Rates
from engine.errors import InputError

from ..storage.audio_io import AudioFileInfo, decode_blocks, probe_audio
from .clock import Clock

log = logging.getLogger(__name__)

PORTAUDIO_HINT = ("the PortAudio library is missing: install the OS package libportaudio2 "
                  "(Debian/Ubuntu: sudo apt-get install libportaudio2; macOS: brew install portaudio)")


class AudioSink(Protocol):
    """Where every source delivers its audio (the server's Pipeline)."""

    async def begin(self, kind: str, sample_rate: int, channels: int, name: str = "",
                    expected_s: float | None = None) -> int: ...

    async def feed(self, block: np.ndarray) -> None: ...

    async def end(self, lost: bool = False, detail: str = "") -> None: ...


class Source(Protocol):
    """What a room plays (ReplaySource, MicSource): audio fed to an AudioSink until the source ends."""

    @property
    def kind(self) -> str: ...  # "replay", "mic"

    @property
    def path(self) -> Path | None: ...  # the file replayed (served at the room's audio path); None: live input

    @property
    def loop(self) -> bool: ...  # the file plays over and over as one stream

    @property
    def overflows(self) -> int: ...  # audio blocks lost on input

    @property
    def failures(self) -> int: ...  # device opens that failed, and devices that went quiet

    async def run(self, sink: AudioSink) -> None: ...


class ReplaySource:
    """A file (decoded block by block as it plays: constant memory) or an in-memory array, fed in blocks at
    real-time pace on ``clock`` (a faster clock replays faster). ``loop`` replays it over and over as one
    stream, re-opening the file for each pass.

    A file is checked when the source is made (``probe_audio``: InputError naming the file); its length,
    announced to the sink, comes from the header. A file that stops decoding part-way plays what decoded.
    """

    kind = "replay"

    def __init__(self, audio: np.ndarray | str | Path, clock: Clock, loop: bool = False, block_s: float = 0.1,
                 rates: Rates = RATES, name: str = "") -> None:
        self.path: Path | None = None  # the file replayed, if any (the server shares it at GET /audio)
        self.audio: np.ndarray | None = None  # the samples, when given in memory
        sr = rates.sample_rate
        if isinstance(audio, (str, Path)):
            self.path = Path(audio)
            name = name or self.path.name
            self.info: AudioFileInfo | None = probe_audio(self.path)
            self.duration_s = self.info.out_samples(sr) / sr
        else:
            self.info = None
            self.audio = np.asarray(audio, np.float32).reshape(-1)
            if self.audio.shape[0] == 0:
                raise InputError(f"{name or 'replay'}: no samples to replay")
            self.duration_s = self.audio.shape[0] / sr
        self.clock = clock
        self.loop = loop
        self.rates = rates
        self.block = max(1, int(round(block_s * sr)))
        self.name = name
        self.overflows = 0
        self.failures = 0  # a file has no device to fail
        self.passes = 0  # passes over the music begun (more than one only with ``loop``)

    async def blocks(self) -> AsyncGenerator[np.ndarray, None]:
        """One pass over the music in blocks of ``block_s`` (the last may be shorter). A file is decoded in
        a worker thread, a decoder block at a time, so reading and resampling never hold up the event loop."""
        self.passes += 1
        if self.audio is not None:
            for s0 in range(0, self.audio.shape[0], self.block):
                yield self.audio[s0: s0 + self.block]
            return
        assert self.path is not None
        decoded = decode_blocks(self.path, self.rates.sample_rate)
        pending: asyncio.Future[np.ndarray | None] | None = None
        try:
            buf = np.zeros(0, np.float32)
            while True:
                pending = asyncio.ensure_future(asyncio.to_thread(next, decoded, None))
                out = await asyncio.shield(pending)  # cancelled: the read still ends before the file closes
                pending = None
                if out is None:
                    break
                buf = np.concatenate([buf, out]) if buf.shape[0] else out
                whole = buf.shape[0] - buf.shape[0] % self.block
                for s0 in range(0, whole, self.block):
                    yield buf[s0: s0 + self.block]
                buf = buf[whole:]
            if buf.shape[0]:
                yield buf
        finally:
            if pending is not None:
                await asyncio.gather(pending, return_exceptions=True)
            decoded.close()

    async def run(self, sink: AudioSink) -> None:
        sr = self.rates.sample_rate
        await sink.begin(self.kind, sr, 1, self.name, None if self.loop else self.duration_s)
        c0 = self.clock.now()
        sent = 0
        try:
            while True:
                async with aclosing(self.blocks()) as blocks:
                    async for b in blocks:
                        await self.clock.sleep_until(c0 + (sent + b.shape[0]) / sr)
                        await sink.feed(b)
                        sent += b.shape[0]
                if not self.loop:
                    break
        except asyncio.CancelledError:
            await asyncio.shield(sink.end(detail="replay stopped"))
            raise
        except InputError as exc:  # the file vanished or broke between passes of a loop
            log.error("%s", exc)
            await asyncio.shield(sink.end(lost=True, detail=str(exc)))
            raise
        await sink.end(detail="end of file")


def import_sounddevice() -> Any:
    """The sounddevice module, or InputError saying which OS package provides PortAudio."""
    try:
        import sounddevice
    except OSError as exc:
        raise InputError(f"cannot use audio devices: {PORTAUDIO_HINT} ({exc})") from exc
    return sounddevice


def input_devices() -> list[dict[str, Any]]:
    """The input devices PortAudio sees: index, name, host API, channels, default sample rate."""
    sd = import_sounddevice()
    try:
        devs = sd.query_devices()
        apis = sd.query_hostapis()
        default_in = sd.default.device[0]
    except Exception as exc:  # PortAudio errors are plain Exceptions with a message
        raise InputError(f"cannot list audio devices: {exc}") from exc
    return [{"index": i, "name": d["name"], "hostapi": apis[d["hostapi"]]["name"],
             "channels": int(d["max_input_channels"]), "sample_rate": float(d["default_samplerate"]),
             "default": i == default_in}
            for i, d in enumerate(devs) if d["max_input_channels"] > 0]


class MicSource:
    """A sounddevice InputStream. Its callback (a PortAudio thread) only copies each block into a bounded
    queue through ``loop.call_soon_threadsafe``; a full queue drops the block and counts an overflow, as
    does PortAudio's own input-overflow flag.

    A device that fails ends the stream as lost and is re-opened until it works again: no block for
    ``lost_after_s`` (the callback stopped: device unplugged), or the stream factory or ``start`` raising
    (PortAudio errors). The device is closed, then re-opened after ``retry_s``, doubling on each failure up
    to ``retry_max_s`` (back to ``retry_s`` once blocks flow); its first block begins a new stream. Only the
    first open must succeed: a wrong device or an unusable format fails at once with InputError.

    ``stream_factory`` replaces ``sounddevice.InputStream`` (tests pass a fake with the same interface).
    """

    kind = "mic"
    path: Path | None = None  # a live input: nothing to serve at the room's audio path
    loop = False

    def __init__(self, device: int | str | None = None, sample_rate: int | None = None, channels: int = 1,
                 block_s: float = 0.05, queue_blocks: int = 64, lost_after_s: float = 2.0,
                 stream_factory: Callable[..., Any] | None = None, retry_s: float = 0.5,
                 retry_max_s: float = 8.0) -> None:
        self.device = device
        self.sample_rate = sample_rate
        self.channels = channels
        self.block_s = block_s
        self.queue_blocks = queue_blocks
        self.lost_after_s = lost_after_s
        self.stream_factory = stream_factory
        self.retry_s = retry_s
        self.retry_max_s = max(retry_s, retry_max_s)
        self.overflows = 0
        self.blocks = 0
        self.opens = 0  # device streams opened and started
        self.failures = 0  # opens or starts that raised, and streams that went quiet
        self.retry_delays: list[float] = []  # every back-off waited before a re-open, in order
        self._delay = retry_s
        self._stopping = False
        self._q: deque[np.ndarray | None] = deque()
        self._wake = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def _what(self) -> str:
        return f"input device {self.device!r}" if self.device is not None else "the default input device"

    def _open(self) -> tuple[Any, int]:
        """Open and start the device's stream; InputError (the stream closed again) when either fails."""
        factory = self.stream_factory
        rate = self.sample_rate
        if factory is None:
            sd = import_sounddevice()
            factory = sd.InputStream
            if rate is None:
                try:
                    rate = int(sd.query_devices(self.device, "input")["default_samplerate"])
                except Exception as exc:
                    raise InputError(f"no usable input device {self.device!r}: {exc}") from exc
        rate = rate or 48_000
        check_format(rate, self.channels, self._what)
        try:
            stream = factory(device=self.device, channels=self.channels, samplerate=rate,
                             blocksize=max(1, int(rate * self.block_s)), dtype="float32", callback=self.callback)
        except InputError:
            raise
        except Exception as exc:
            raise InputError(f"cannot open {self._what}: {exc}") from exc
        try:
            stream.start()
        except Exception as exc:
            self._close(stream)
            raise InputError(f"cannot start {self._what}: {exc}") from exc
        self.opens += 1
        return stream, rate

    def _close(self, stream: Any) -> None:
        """Stop and close a stream; a dead device's errors are logged, not raised."""
        try:
            stream.stop()
        except Exception as exc:
            log.debug("stopping %s: %s", self._what, exc)
        try:
            stream.close()
        except Exception as exc:
            log.debug("closing %s: %s", self._what, exc)

    def callback(self, indata: np.ndarray, frames: int, time_info: Any, status: Any) -> None:
        """The PortAudio callback: copy, hand to the event loop, nothing else."""
        loop = self._loop
        if loop is None:
            return
        overflow = bool(getattr(status, "input_overflow", False))
        try:
            loop.call_soon_threadsafe(self._put, indata.copy(), overflow)
        except RuntimeError:  # the loop closed while the device was still running
            pass

    def _put(self, block: np.ndarray, overflow: bool) -> None:
        if overflow:
            self.overflows += 1
        if len(self._q) >= self.queue_blocks:
            self.overflows += 1
            return
        self._q.append(block)
        self._wake.set()

    def stop(self) -> None:
        """Finish after the blocks already delivered (call on the event loop)."""
        self._stopping = True
        self._q.append(None)
        self._wake.set()

    async def _next(self, timeout: float | None) -> np.ndarray | None:
        while not self._q:
            self._wake.clear()
            await asyncio.wait_for(self._wake.wait(), timeout)
        return self._q.popleft()

    async def _sleep(self, seconds: float) -> bool:
        """Wait ``seconds`` unless stopped first; True when stopped."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + seconds
        while not self._stopping:
            left = deadline - loop.time()
            if left <= 0:
                return False
            self._wake.clear()
            try:
                await asyncio.wait_for(self._wake.wait(), left)
            except TimeoutError:
                return False
        return True

    async def _reopen(self) -> tuple[Any, int] | None:
        """Back off, then open the device again, until it opens (None: stopped meanwhile)."""
        while True:
            delay = self._delay
            self._delay = min(2.0 * delay, self.retry_max_s)
            self.retry_delays.append(delay)
            if await self._sleep(delay):
                return None
            self._q = deque(b for b in self._q if b is None)  # stale blocks of the closed stream
            try:
                opened = await asyncio.to_thread(self._open)  # PortAudio may block: never on the event loop
            except InputError as exc:
                self.failures += 1
                log.warning("%s (retrying in %.3g s)", exc, self._delay)
                continue
            log.info("%s is open again", self._what)
            return opened

    async def run(self, sink: AudioSink) -> None:
        self._loop = asyncio.get_running_loop()
        self._stopping = False
        # the first open fails at once (a wrong device); PortAudio may block, so not on the event loop
        opened: tuple[Any, int] | None = await asyncio.to_thread(self._open)
        streaming = False
        reported = 0
        try:
            while opened is not None:
                stream, rate = opened
                try:
                    block = await self._next(self.lost_after_s)
                except TimeoutError:
                    self.failures += 1
                    if streaming:
                        await sink.end(lost=True, detail=f"no audio from the device for {self.lost_after_s:g} s")
                        streaming = False
                    log.warning("no audio from %s for %g s: re-opening it", self._what, self.lost_after_s)
                    opened = None
                    await asyncio.to_thread(self._close, stream)  # a dead device's close may block too
                    opened = await self._reopen()
                    continue
                if block is None:
                    break
                self._delay = self.retry_s
                if not streaming:
                    await sink.begin(self.kind, rate, self.channels, str(self.device or "default input"))
                    streaming = True
                self.blocks += 1
                await sink.feed(block)
                if self.overflows > reported:
                    log.warning("microphone input overflow: %d block(s) lost so far", self.overflows)
                    reported = self.overflows
        finally:
            try:
                if opened is not None:
                    self._close(opened[0])
            finally:
                if streaming:
                    await asyncio.shield(sink.end(detail="microphone stopped"))
