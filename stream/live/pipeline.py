"""The driver of a room's live sessions: blocks in, hops to the worker, frames paced on the music clock to
each frame sink (one per frame rate). The session itself (engine.choreography.session) is pure; this module waits."""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from engine.choreography.choreographer import Choreographer
from engine.choreography.hops import Hop
from engine.choreography.live import HopResult, LiveDancer
from engine.choreography.session import LiveSession
from engine.choreography.timeline import frame_node
from engine.config import RATES, Rates
from engine.errors import InputError
from engine.models.listen import ListenerModel
from engine.motion.bones import Rig
from engine.wire import Message, Pose, Status

from .clock import Clock, MusicClock
from .worker import Worker, timed

log = logging.getLogger(__name__)


class FrameSink(Protocol):
    """Where one frame rate's messages go (the server's subscriber group; a test's list)."""

    fps: int

    @property
    def active(self) -> bool:
        """Someone takes the messages now (frames are worth making)."""
        ...

    @property
    def active_since(self) -> float | None:
        """``time.monotonic()`` when someone began taking them (None while nobody does)."""
        ...

    def publish(self, msg: Message, is_frame: bool = True) -> None: ...

    async def wait_change(self, *also: Any) -> None:
        """Wait until ``active`` may have changed, or one of ``also`` is done."""
        ...


@dataclass
class StreamInfo:
    """A stream's identity as the status messages tell it."""

    id: int
    kind: str
    name: str


class LiveStream:
    """One continuous piece of music from sample 0 as the driver holds it: its pure session (samples, hops,
    timeline), its music clock, its pacers and the event its changes set."""

    def __init__(self, info: StreamInfo, dancer: LiveDancer, clock: Clock, sample_rate: int, channels: int,
                 expected_s: float | None = None) -> None:
        self.info = info
        self._event = asyncio.Event()  # before the session: it reports its first change while it starts
        name = f"stream {info.id} ({info.kind}{': ' + info.name if info.name else ''})"
        self.session = LiveSession(dancer, sample_rate, channels, name, expected_s, self._changed)
        self.music = MusicClock(clock)
        self.pacers: list[asyncio.Task[None]] = []
        self.progress: dict[int, int] = {}
        self.ended = False
        self.done = asyncio.Event()

    @property
    def id(self) -> int:
        return self.info.id

    @property
    def timeline(self) -> Any:
        return self.session.timeline

    def changed(self) -> asyncio.Event:
        """An event set at the session's next change (a node, the end, the stream's length)."""
        return self._event

    def _changed(self) -> None:
        self._event.set()
        self._event = asyncio.Event()

    async def wait_node(self, t: int) -> bool:
        """Wait for node t; False when the stream was completed without it."""
        while t not in self.session.timeline.nodes:
            if self.session.complete():
                return False
            await self._event.wait()
        return True


@dataclass(frozen=True)
class _Begin:
    stream: LiveStream


@dataclass(frozen=True)
class _End:
    stream: LiveStream
    lost: bool
    detail: str


_Job = _Begin | tuple[LiveStream, Hop] | _End


class Pipeline:
    """The sink every source feeds (``begin``, ``feed``, ``end``) and the engine task that drives the dance.

    Sources await ``feed``: the hop queue is bounded, so a source that outruns the engine waits. The
    worker thread owns the Choreographer (the dancer's state); this event loop only moves hops, nodes and
    frames. ``sinks``: one FrameSink per frame rate; the frame counter ``seq`` of each rate is counted here
    (from the pipeline's start).

    ``lead_s``: the engine takes the node for second t ``lead_s`` before it falls due (audio up to
    t + latency - lead), so a hop's compute time never stalls the frames (0: at the moment it is due).
    """

    def __init__(self, chor: Choreographer, worker: Worker, clock: Clock, latency_s: float,
                 sinks: dict[int, FrameSink], rates: Rates = RATES, hop_queue: int = 8, rig: Rig | None = None,
                 lead_s: float = 0.0, listener: ListenerModel | None = None, mode: str | None = None) -> None:
        self.rates = rates
        self.clock = clock
        self.latency_s = latency_s
        self.lead_s = lead_s
        self.worker = worker
        self.dancer = LiveDancer(chor, latency_s, rates, rig=rig, lead_s=lead_s, listener=listener, mode=mode)
        self.seconds_heard: dict[str, int] = {}  # nodes streamed per thing heard (music, speech, quiet)
        self.seconds_danced = 0  # nodes streamed that danced (the rest idled)
        self.sinks = sinks
        self.seq = dict.fromkeys(sinks, 0)  # the next frame's seq per frame rate (from the pipeline's start)
        self.jobs: asyncio.Queue[_Job] = asyncio.Queue(maxsize=hop_queue)
        self.current: LiveStream | None = None  # the stream being fed
        self.playing: LiveStream | None = None  # the stream being danced (may lag behind ``current``)
        self.streams_started = 0
        self.predicted_frames = 0
        self.samples_repaired = 0  # NaN/Inf or overloaded input samples replaced, over every stream
        self.hop_cpu_ms: deque[float] = deque(maxlen=2048)  # the worker's CPU time per hop (recent)
        self._task: asyncio.Task[None] | None = None
        self._finishers: set[asyncio.Task[None]] = set()
        self._streams: dict[int, LiveStream] = {}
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
        self.current = LiveStream(info, self.dancer, self.clock, sample_rate, channels, expected_s)
        self._streams[info.id] = self.current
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
        hops = s.session.feed(block)
        s.music.advance(s.session.received_s)
        for hop in hops:
            self._level(s, hop)
            await self.jobs.put((s, hop))

    async def end(self, lost: bool = False, detail: str = "") -> None:
        """The current stream ended (``lost``: it vanished without saying so)."""
        s = self.current
        if s is None or self.stopped:
            return
        self.current = None
        self.samples_repaired += s.session.repaired
        hops = s.session.finish()
        s.music.advance(s.session.received_s)
        s.music.end()
        for hop in hops:
            self._level(s, hop)
            await self.jobs.put((s, hop))
        await self.jobs.put(_End(s, lost, detail))

    def _level(self, s: LiveStream, hop: Hop) -> None:
        change = s.session.level_change(hop) if hop.n else None
        if change is not None:
            self.status(s, change, hop.t1)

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
                    s, hop = job
                    try:
                        res, wall_s, _ = await self.worker.run(timed, s.session.recover, hop)
                        self._take(s, res, wall_s)
                    except Exception:
                        log.exception("could not hold the pose for the failed hop")
                    if hop.last and not s.session.complete():
                        s.session.timeline.finish()  # let the stream end with the nodes it has

    async def _do(self, job: _Job) -> None:
        if isinstance(job, _Begin):
            if self.playing is not None:
                await self.playing.done.wait()
            s = job.stream
            self.playing = s
            self.status(s, "started", 0.0)
            self._take(s, *await self.worker.run(timed, s.session.begin))
            s.pacers = [asyncio.get_running_loop().create_task(self._pace(s, fps, sink), name=f"pacer-{s.id}-{fps}")
                        for fps, sink in self.sinks.items()]
        elif isinstance(job, _End):
            task = asyncio.get_running_loop().create_task(self._finish(job))
            self._finishers.add(task)
            task.add_done_callback(self._finishers.discard)
        else:
            s, hop = job
            self._take(s, *await self.worker.run(timed, s.session.dance, hop))

    def _take(self, s: LiveStream, res: HopResult, wall_s: float, cpu_s: float | None = None) -> None:
        self.worker.record(wall_s)
        if cpu_s is not None:
            self.hop_cpu_ms.append(cpu_s * 1000.0)
        for node in res.nodes:
            self.predicted_frames += node.predicted
            self.seconds_heard[node.hearing] = self.seconds_heard.get(node.hearing, 0) + 1
            self.seconds_danced += node.dancing
        s.session.take(res)

    async def _finish(self, job: _End) -> None:
        s = job.stream
        await asyncio.gather(*s.pacers, return_exceptions=True)
        s.ended = True
        dur = s.session.timeline.duration_s
        if dur is not None:  # nodes chosen ahead for seconds past the end (latency 0) were never heard or streamed
            for t, node in s.session.timeline.nodes.items():
                if t * self.rates.hop_seconds >= dur:
                    self.seconds_heard[node.hearing] -= 1
                    self.seconds_danced -= node.dancing
        self.status(s, "lost" if job.lost else "ended", dur or 0.0, duration_s=dur, detail=job.detail)
        log.info("stream %d %s after %.2f s of music", s.id, "lost" if job.lost else "ended", dur or 0.0)
        s.done.set()
        if self.playing is s:
            self.playing = None

    async def _pace(self, s: LiveStream, fps: int, sink: FrameSink) -> None:
        """Send frame i (music time i / fps) once its node exists and the music has reached i / fps + latency.

        While nobody takes the sink's frames (no subscriber, no tap) the pacer sleeps instead of counting
        frames one by one; when someone comes it goes on from the frame it would have reached, with ``seq``
        advanced by the frames it passed, as if it had counted them."""
        session = s.session
        i = 0
        while True:
            total = session.n_frames(fps)
            if total is not None and i >= total:
                break
            if not sink.active:
                i = await self._idle(s, fps, sink, i)
                if not sink.active:
                    break  # the stream ended while nobody watched
                continue
            t = frame_node(i, fps, self.rates)
            if not await s.wait_node(t):
                break
            await s.music.wait_until(i / fps + self.latency_s)
            total = session.n_frames(fps)
            if total is not None and i >= total:  # the audio ended while this frame waited
                break
            if sink.active:
                f = session.frame(i, fps)
                sink.publish(Pose(seq=self.seq[fps], t=f.t, sent=time.time(), positions=f.positions, frame=i,
                                  stream=s.id, beat=f.beat, music_beat=f.music_beat, rotations=f.rotations,
                                  hearing=f.hearing, dancing=f.dancing))
            self.seq[fps] += 1
            i += 1
            self._progress(s, fps, t)

    async def _idle(self, s: LiveStream, fps: int, sink: FrameSink, i: int) -> int:
        """Wait while ``sink`` has no taker; returns the frame a pacer that counted every frame would be at. The frames
        skipped are those due before the taker came, however late this task wakes to see it."""
        session = s.session
        while True:
            since = sink.active_since
            j = session.due(i, fps, s.music.position(None if since is None else self.clock.at(since)))
            if j > i:
                self.seq[fps] += j - i
                i = j
            self._progress(s, fps, frame_node(i, fps, self.rates))
            total = session.n_frames(fps)
            over = (total is not None and i >= total) or (session.complete() and session.node(i, fps) is None)
            if sink.active or over:
                return i
            if session.complete() and total is not None:  # no change will come: the music plays the rest out
                await sink.wait_change(s.music.wait_until((total - 1) / fps + self.latency_s))
            else:
                await sink.wait_change(s.changed().wait())

    def _progress(self, s: LiveStream, fps: int, t: int) -> None:
        """Pacer ``fps`` needs no node before ``t`` any more: drop those every pacer has passed."""
        if s.progress.get(fps) != t:
            s.progress[fps] = t
            if len(s.progress) == len(self.sinks):
                s.session.forget_before(min(s.progress.values()))

    # ------------------------------------------------------------------ status
    def status(self, s: LiveStream | None, state: str, t: float, duration_s: float | None = None,
               detail: str = "") -> None:
        msg = Status(state=state, t=t, sent=time.time(), stream=s.id if s else 0,
                     epoch_t0=s.music.epoch_t0 if s else 0.0, duration_s=duration_s, detail=detail)
        for sink in self.sinks.values():
            sink.publish(msg, is_frame=False)

    @property
    def state(self) -> str:
        """waiting (no stream) or streaming."""
        return "streaming" if self.playing is not None or self.current is not None else "waiting"

    @property
    def stream(self) -> LiveStream | None:
        """The stream being danced, else the one being fed (None: none)."""
        return self.playing or self.current

    def epoch_t0(self) -> float:
        """The current stream's music time 0 as Unix time (0: no stream)."""
        s = self.stream
        return s.music.epoch_t0 if s is not None else 0.0

    def repaired(self) -> int:
        """Input samples replaced so far (NaN/Inf, or beyond the sample limit), over every stream."""
        c = self.current
        return self.samples_repaired + (c.session.repaired if c is not None else 0)

    def music_time(self) -> float:
        s = self.stream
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
