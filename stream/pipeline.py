"""The one audio path after the source: blocks -> hops -> engine thread -> timeline -> paced frames per fps."""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass

import numpy as np

from engine.choreographer import Choreographer
from engine.config import RATES, Rates
from engine.dance import n_output_frames
from engine.errors import InputError
from engine.retarget import Rig, nlerp
from engine.wire import Pose, Status

from .clock import Clock, MusicClock
from .fanout import Group
from .hops import AudioConverter, Hop, HopScheduler
from .worker import EngineThread, HopResult, LiveDancer, NodeFrames

log = logging.getLogger(__name__)
_NO_ROTATIONS = np.zeros((0, 4), np.float32)


class Timeline:
    """The nodes of one stream as they are chosen, sampled at any of the output frame rates.

    Frame i at rate f is music time i / f. At 20 fps it is the engine's frame exactly; at 30 and 60 it is
    interpolated between the node's 20-fps frames, and past a node's last frame extrapolated from its last
    two (the next node may not exist yet at low latency), so the output never depends on timing.
    """

    def __init__(self, rates: Rates = RATES) -> None:
        self.rates = rates
        self.nodes: dict[int, NodeFrames] = {}
        self.duration_s: float | None = None  # the stream's length once its audio ended
        self.expected_s: float | None = None  # the length the source announced (a file's), if any
        self.complete = False  # every node of the stream has been chosen
        self._changed = asyncio.Event()

    def add(self, node: NodeFrames) -> None:
        self.nodes[node.t] = node
        self._notify()

    def expect(self, duration_s: float) -> None:
        """The source knows the stream's length in advance: no frame past it is sent."""
        self.expected_s = duration_s
        self._notify()

    def end(self, duration_s: float) -> None:
        """The audio ended after ``duration_s`` seconds."""
        self.duration_s = duration_s
        self._notify()

    def finish(self) -> None:
        """The engine chose the stream's last node."""
        self.complete = True
        self._notify()

    def n_frames(self, fps: int) -> int | None:
        """Frames of the stream at ``fps`` (the length of `choreograph dance`), once known.

        Before the audio ends that is only known when the source announced it. At low latency a
        stream that ends unannounced (a microphone, a publisher without a length) may have sent up to
        the music clock's lead of frames past its end."""
        d = self.duration_s if self.duration_s is not None else self.expected_s
        return None if d is None else n_output_frames(d, fps)

    async def wait_node(self, t: int) -> bool:
        """Wait for node t; False when the stream was completed without it."""
        while t not in self.nodes:
            if self.complete:
                return False
            ev = self._changed
            await ev.wait()
        return True

    def sample(self, i: int, fps: int) -> tuple[np.ndarray, bool]:
        """(J, 3) positions of frame i at fps, and whether a motion beat falls on it (node must exist)."""
        n = self.rates.motion_fps
        num = i * n
        j0, rem = divmod(num, fps)
        node = self.nodes[j0 // n]
        k = j0 % n
        w = node.world
        if rem == 0:
            pos = w[k]
        else:
            frac = rem / fps
            nxt = w[k + 1] if k + 1 < n else w[k] + (w[k] - w[k - 1])
            pos = (w[k] * (1.0 - frac) + nxt * frac).astype(np.float32)
        beat = bool(j0 * fps > (i - 1) * n and np.any(node.beats == k))
        return pos, beat

    def frame(self, i: int, fps: int) -> tuple[np.ndarray, bool, np.ndarray | None, bool]:
        """Frame i at fps: positions and motion beat as ``sample``, the local bone rotations (B, 4)
        interpolated the same way (normalised lerp of the node's 20-fps quaternions; None without a
        rig), and whether a music beat falls on it (the frame whose span [i / fps, (i + 1) / fps) holds it)."""
        pos, beat = self.sample(i, fps)
        n = self.rates.motion_fps
        j0, rem = divmod(i * n, fps)
        node = self.nodes[j0 // n]
        k = j0 % n
        rot = node.rotations
        if rot is not None and rem:
            frac = rem / fps
            rot = nlerp(rot[k], rot[k + 1], frac) if k + 1 < n else nlerp(rot[k - 1], rot[k], 1.0 + frac)
        elif rot is not None:
            rot = rot[k]
        t0 = node.t * self.rates.hop_seconds
        music_beat = bool(np.any(np.floor((t0 + node.music_beats) * fps + 1e-9).astype(np.int64) == i))
        return pos, beat, rot, music_beat

    def trim(self, below: int) -> None:
        """Forget nodes before ``below`` (every pacer has passed them)."""
        for t in [t for t in self.nodes if t < below]:
            del self.nodes[t]

    def _notify(self) -> None:
        self._changed.set()
        self._changed = asyncio.Event()


@dataclass
class StreamInfo:
    """A stream's identity as the status messages tell it."""

    id: int
    kind: str
    name: str


class Stream:
    """One continuous piece of music from sample 0: its scheduler, music clock, timeline and pacers."""

    def __init__(self, info: StreamInfo, clock: Clock, sample_rate: int, channels: int, rates: Rates) -> None:
        self.info = info
        self.rates = rates
        self.converter = AudioConverter(sample_rate, channels, rates,
                                        name=f"stream {info.id} ({info.kind}{': ' + info.name if info.name else ''})")
        self.scheduler = HopScheduler(rates)
        self.music = MusicClock(clock)
        self.timeline = Timeline(rates)
        self.pacers: list[asyncio.Task[None]] = []
        self.progress: dict[int, int] = {}
        self.silent = False
        self.ended = False
        self.done = asyncio.Event()

    @property
    def id(self) -> int:
        return self.info.id


@dataclass(frozen=True)
class _Begin:
    stream: Stream


@dataclass(frozen=True)
class _End:
    stream: Stream
    lost: bool
    detail: str


_Job = _Begin | tuple[Stream, Hop] | _End


class Pipeline:
    """The sink every source feeds (``begin``, ``feed``, ``end``) and the engine task that drives the dance.

    Sources await ``feed``: the hop queue is bounded, so a source that outruns the engine waits. The
    engine thread owns the Choreographer; this event loop only moves hops, nodes and frames.
    """

    def __init__(self, chor: Choreographer, engine: EngineThread, clock: Clock, latency_s: float,
                 groups: dict[int, Group], rates: Rates = RATES, hop_queue: int = 8, rig: Rig | None = None) -> None:
        self.rates = rates
        self.clock = clock
        self.latency_s = latency_s
        self.engine = engine
        self.dancer = LiveDancer(chor, latency_s, rates, rig=rig)
        self.groups = groups
        self.jobs: asyncio.Queue[_Job] = asyncio.Queue(maxsize=hop_queue)
        self.current: Stream | None = None  # the stream being fed
        self.playing: Stream | None = None  # the stream being danced (may lag behind ``current``)
        self.streams_started = 0
        self.predicted_frames = 0
        self.samples_repaired = 0  # NaN/Inf or overloaded input samples replaced, over every stream
        self._task: asyncio.Task[None] | None = None
        self._finishers: set[asyncio.Task[None]] = set()
        self._streams: dict[int, Stream] = {}
        self.stopped = False  # after ``stop`` the sink ignores everything

    # ------------------------------------------------------------------ the sink
    async def begin(self, kind: str, sample_rate: int, channels: int, name: str = "",
                    expected_s: float | None = None) -> int:
        """A new stream starts at music time 0 (ends the current one first, if any).

        ``expected_s``: the stream's length when the source knows it (a file), so that no frame past
        the end goes out even at latency 0."""
        if self.stopped:
            return 0
        if self.current is not None:
            await self.end(detail="replaced by a new stream")
        self.streams_started += 1
        info = StreamInfo(self.streams_started, kind, name)
        self.current = Stream(info, self.clock, sample_rate, channels, self.rates)
        self._streams[info.id] = self.current
        if expected_s is not None:
            self.current.timeline.expect(expected_s)
        for old in [k for k in self._streams if k <= info.id - 8]:
            del self._streams[old]
        log.info("stream %d from %s%s: %d Hz, %d channel(s)", info.id, kind, f" ({name})" if name else "",
                 sample_rate, channels)
        await self.jobs.put(_Begin(self.current))
        return info.id

    async def feed(self, block: np.ndarray) -> None:
        """Samples of the current stream, in its format, as they arrive."""
        s = self.current
        if self.stopped:
            return
        if s is None:
            raise InputError("audio before the stream began")
        mono = s.converter.convert(block)
        hops = s.scheduler.feed(mono)
        s.music.advance(s.scheduler.samples / self.rates.sample_rate)
        for hop in hops:
            self._silence(s, hop)
            await self.jobs.put((s, hop))

    async def end(self, lost: bool = False, detail: str = "") -> None:
        """The current stream ended (``lost``: it vanished without saying so)."""
        s = self.current
        if s is None or self.stopped:
            return
        self.current = None
        self.samples_repaired += s.converter.nonfinite + s.converter.clamped
        hops = s.scheduler.feed(s.converter.flush())
        hops.append(s.scheduler.finish())
        duration = s.scheduler.samples / self.rates.sample_rate
        s.music.advance(duration)
        s.music.end()
        s.timeline.end(duration)
        for hop in hops:
            await self.jobs.put((s, hop))
        await self.jobs.put(_End(s, lost, detail))

    def _silence(self, s: Stream, hop: Hop) -> None:
        if hop.silent != s.silent:
            s.silent = hop.silent
            self.status(s, "silent" if hop.silent else "playing", hop.t1)

    # ------------------------------------------------------------------ the engine task
    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="choreo-engine-feed")

    async def _run(self) -> None:
        while True:
            job = await self.jobs.get()
            try:
                await self._do(job)
            except Exception:  # an engine bug must not stop the server: log it, keep serving
                log.exception("engine failed on %s", type(job).__name__)
                if isinstance(job, tuple):  # held nodes stand in for the hop's seconds: no pacer waits forever
                    try:
                        self._take(job[0], await self.engine.run(self.dancer.recover, job[1]))
                    except Exception:
                        log.exception("could not hold the pose for the failed hop")
                    if job[1].last and not job[0].timeline.complete:
                        job[0].timeline.finish()  # let the stream end with the nodes it has

    async def _do(self, job: _Job) -> None:
        if isinstance(job, _Begin):
            if self.playing is not None:
                await self.playing.done.wait()
            s = job.stream
            self.playing = s
            self.status(s, "started", 0.0)
            self._take(s, await self.engine.run(self.dancer.begin))
            s.pacers = [asyncio.get_running_loop().create_task(self._pace(s, g), name=f"pacer-{s.id}-{f}")
                        for f, g in self.groups.items()]
        elif isinstance(job, _End):
            task = asyncio.get_running_loop().create_task(self._finish(job))
            self._finishers.add(task)
            task.add_done_callback(self._finishers.discard)
        else:
            s, hop = job
            self._take(s, await self.engine.run(self.dancer.hop, hop))

    def _take(self, s: Stream, res: HopResult) -> None:
        self.engine.record(res.compute_s)
        for node in res.nodes:
            self.predicted_frames += node.predicted
            s.timeline.add(node)
        if res.duration_s is not None:
            s.timeline.end(res.duration_s)
            s.timeline.finish()

    async def _finish(self, job: _End) -> None:
        s = job.stream
        await asyncio.gather(*s.pacers, return_exceptions=True)
        s.ended = True
        dur = s.timeline.duration_s
        self.status(s, "lost" if job.lost else "ended", dur or 0.0, duration_s=dur, detail=job.detail)
        log.info("stream %d %s after %.2f s of music", s.id, "lost" if job.lost else "ended", dur or 0.0)
        s.done.set()
        if self.playing is s:
            self.playing = None

    async def _pace(self, s: Stream, group: Group) -> None:
        """Send frame i (music time i / fps) once its node exists and the music has reached i / fps + latency."""
        fps, n = group.fps, self.rates.motion_fps
        i = 0
        while True:
            total = s.timeline.n_frames(fps)
            if total is not None and i >= total:
                break
            t = (i * n // fps) // n
            if not await s.timeline.wait_node(t):
                break
            tau = i / fps
            await s.music.wait_until(tau + self.latency_s)
            total = s.timeline.n_frames(fps)
            if total is not None and i >= total:  # the audio ended while this frame waited
                break
            if group.active:
                pos, beat, rot, music_beat = s.timeline.frame(i, fps)
                group.publish(Pose(seq=group.seq, t=tau, sent=time.time(), positions=pos, frame=i, stream=s.id,
                                   beat=beat, music_beat=music_beat, rotations=_NO_ROTATIONS if rot is None else rot))
            group.seq += 1
            i += 1
            if s.progress.get(fps) != t:
                s.progress[fps] = t
                if len(s.progress) == len(self.groups):
                    s.timeline.trim(min(s.progress.values()))

    # ------------------------------------------------------------------ status
    def status(self, s: Stream | None, state: str, t: float, duration_s: float | None = None, detail: str = "") -> None:
        msg = Status(state=state, t=t, sent=time.time(), stream=s.id if s else 0,
                     epoch_t0=s.music.epoch_t0 if s else 0.0, duration_s=duration_s, detail=detail)
        for g in self.groups.values():
            g.publish(msg, is_frame=False)

    @property
    def state(self) -> str:
        """waiting (no stream) or streaming."""
        return "streaming" if self.playing is not None or self.current is not None else "waiting"

    def repaired(self) -> int:
        """Input samples replaced so far (NaN/Inf, or beyond the sample limit), over every stream."""
        c = self.current
        return self.samples_repaired + (c.converter.nonfinite + c.converter.clamped if c is not None else 0)

    def music_time(self) -> float:
        s = self.playing or self.current
        return round(s.music.position(), 3) if s is not None else 0.0

    async def wait_idle(self) -> None:
        """Wait until no stream is being fed or danced (the last one's frames and status went out)."""
        while self.current is not None or self.playing is not None:
            s = self.playing or self.current
            assert s is not None
            await s.done.wait()

    async def wait_done(self, stream_id: int) -> None:
        """Wait until stream ``stream_id`` has ended and its last frame and status were sent."""
        s = self._streams.get(stream_id)
        if s is not None:
            await s.done.wait()

    async def stop(self) -> None:
        """Cancel the engine task and every pacer (the server is shutting down)."""
        self.stopped = True
        tasks = [t for t in (self._task,) if t is not None]
        for s in (self.playing, self.current):
            if s is not None:
                tasks += s.pacers
        tasks += list(self._finishers)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
