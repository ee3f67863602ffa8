"""The one audio path after the source: blocks -> hops -> engine thread -> timeline -> paced frames per fps."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from engine.choreography.choreographer import Choreographer
from engine.choreography.hops import AudioConverter, Hop, HopScheduler, engine_first_hop
from engine.choreography.live import HopResult, LiveDancer
from engine.choreography.timeline import Timeline
from engine.config import RATES, Rates
from engine.errors import InputError
from engine.models.listen import ListenerModel
from engine.motion.retarget import Rig
from engine.wire import Pose, Status

from ..net.fanout import Group
from .clock import Clock, MusicClock
from .engine_thread import EngineThread, timed

log = logging.getLogger(__name__)
_NO_ROTATIONS = np.zeros((0, 4), np.float32)


class LiveTimeline(Timeline):
    """A stream's ``Timeline`` whose changes wake the pacers waiting on them (on the event loop)."""

    def __init__(self, rates: Rates = RATES) -> None:
        self._event = asyncio.Event()
        super().__init__(rates)

    async def wait_node(self, t: int) -> bool:
        """Wait for node t; False when the stream was completed without it."""
        while t not in self.nodes:
            if self.complete:
                return False
            ev = self._event
            await ev.wait()
        return True

    def changed(self) -> asyncio.Event:
        """An event set at the next change (a node, the end, the stream's length)."""
        return self._event

    def _changed(self) -> None:
        self._event.set()
        self._event = asyncio.Event()


@dataclass
class StreamInfo:
    """A stream's identity as the status messages tell it."""

    id: int
    kind: str
    name: str


class LiveStream:
    """One continuous piece of music from sample 0: its schedulers, music clock, timeline and pacers.

    Two cuts of the same samples: ``scheduler`` into whole seconds from 0 (silence and its status), and
    ``engine_hops`` into the hops the engine takes, which end ``lead_s`` before a node falls due."""

    def __init__(self, info: StreamInfo, clock: Clock, sample_rate: int, channels: int, rates: Rates,
                 engine_first: int | None = None) -> None:
        self.info = info
        self.rates = rates
        self.converter = AudioConverter(sample_rate, channels, rates,
                                        name=f"stream {info.id} ({info.kind}{': ' + info.name if info.name else ''})")
        self.scheduler = HopScheduler(rates)
        self.engine_hops = HopScheduler(rates, engine_first)
        self.music = MusicClock(clock)
        self.timeline = LiveTimeline(rates)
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
    engine thread owns the Choreographer; this event loop only moves hops, nodes and frames.

    ``lead_s``: the engine takes the node for second t ``lead_s`` before it falls due (audio up to
    t + latency - lead), so a hop's compute time never stalls the frames (0: at the moment it is due).
    """

    def __init__(self, chor: Choreographer, engine: EngineThread, clock: Clock, latency_s: float,
                 groups: dict[int, Group], rates: Rates = RATES, hop_queue: int = 8, rig: Rig | None = None,
                 lead_s: float = 0.0, listener: ListenerModel | None = None, mode: str | None = None) -> None:
        self.rates = rates
        self.clock = clock
        self.latency_s = latency_s
        self.lead_s = lead_s
        self.engine = engine
        self.dancer = LiveDancer(chor, latency_s, rates, rig=rig, lead_s=lead_s, listener=listener, mode=mode)
        self.seconds_heard: dict[str, int] = {}  # nodes streamed per thing heard (music, speech, quiet)
        self.seconds_danced = 0  # nodes streamed that danced (the rest idled)
        self.groups = groups
        self.jobs: asyncio.Queue[_Job] = asyncio.Queue(maxsize=hop_queue)
        self.current: LiveStream | None = None  # the stream being fed
        self.playing: LiveStream | None = None  # the stream being danced (may lag behind ``current``)
        self.streams_started = 0
        self.predicted_frames = 0
        self.samples_repaired = 0  # NaN/Inf or overloaded input samples replaced, over every stream
        self.hop_cpu_ms: deque[float] = deque(maxlen=2048)  # the engine thread's CPU time per hop (recent)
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
        self.current = LiveStream(info, self.clock, sample_rate, channels, self.rates,
                              engine_first_hop(self.latency_s, self.lead_s, self.rates))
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
        for second in s.scheduler.feed(mono):
            self._silence(s, second)
        hops = s.engine_hops.feed(mono)
        s.music.advance(s.scheduler.samples / self.rates.sample_rate)
        for hop in hops:
            await self.jobs.put((s, hop))

    async def end(self, lost: bool = False, detail: str = "") -> None:
        """The current stream ended (``lost``: it vanished without saying so)."""
        s = self.current
        if s is None or self.stopped:
            return
        self.current = None
        self.samples_repaired += s.converter.nonfinite + s.converter.clamped
        rest = s.converter.flush()
        s.scheduler.feed(rest)
        hops = s.engine_hops.feed(rest)
        hops.append(s.engine_hops.finish())
        duration = s.engine_hops.samples / self.rates.sample_rate
        s.music.advance(duration)
        s.music.end()
        s.timeline.end(duration)
        for hop in hops:
            await self.jobs.put((s, hop))
        await self.jobs.put(_End(s, lost, detail))

    def _silence(self, s: LiveStream, hop: Hop) -> None:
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
                        res, wall_s, _ = await self.engine.run(timed, self.dancer.recover, job[1])
                        self._take(job[0], res, wall_s)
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
            self._take(s, *await self.engine.run(timed, self.dancer.begin))
            s.pacers = [asyncio.get_running_loop().create_task(self._pace(s, g), name=f"pacer-{s.id}-{f}")
                        for f, g in self.groups.items()]
        elif isinstance(job, _End):
            task = asyncio.get_running_loop().create_task(self._finish(job))
            self._finishers.add(task)
            task.add_done_callback(self._finishers.discard)
        else:
            s, hop = job
            self._take(s, *await self.engine.run(timed, self.dancer.hop, hop))

    def _take(self, s: LiveStream, res: HopResult, wall_s: float, cpu_s: float | None = None) -> None:
        self.engine.record(wall_s)
        if cpu_s is not None:
            self.hop_cpu_ms.append(cpu_s * 1000.0)
        for node in res.nodes:
            self.predicted_frames += node.predicted
            self.seconds_heard[node.hearing] = self.seconds_heard.get(node.hearing, 0) + 1
            self.seconds_danced += node.dancing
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

    async def _pace(self, s: LiveStream, group: Group) -> None:
        """Send frame i (music time i / fps) once its node exists and the music has reached i / fps + latency.

        While nobody takes the group's frames (no subscriber, no tap) the pacer sleeps instead of counting
        frames one by one; when someone comes it goes on from the frame it would have reached, with ``seq``
        advanced by the frames it passed, as if it had counted them."""
        fps, n = group.fps, self.rates.motion_fps
        i = 0
        while True:
            total = s.timeline.n_frames(fps)
            if total is not None and i >= total:
                break
            if not group.active:
                i = await self._idle(s, group, i)
                if not group.active:
                    break  # the stream ended while nobody watched
                continue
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
                node = s.timeline.nodes[t]
                group.publish(Pose(seq=group.seq, t=tau, sent=time.time(), positions=pos, frame=i, stream=s.id,
                                   beat=beat, music_beat=music_beat, rotations=_NO_ROTATIONS if rot is None else rot,
                                   hearing=node.hearing, dancing=node.dancing))
            group.seq += 1
            i += 1
            self._progress(s, fps, t)

    async def _idle(self, s: LiveStream, group: Group, i: int) -> int:
        """Wait while ``group`` has no taker; returns the frame a pacer that counted every frame would be at."""
        while True:
            j = self._reached(s, group.fps, i)
            if j > i:
                group.seq += j - i
                i = j
            self._progress(s, group.fps, (i * self.rates.motion_fps // group.fps) // self.rates.motion_fps)
            total = s.timeline.n_frames(group.fps)
            over = (total is not None and i >= total) or (s.timeline.complete and not self._has_node(s, group.fps, i))
            if group.active or over:
                return i
            if s.timeline.complete and total is not None:  # no change will come: the music plays the rest out
                await group.wait_change(s.music.wait_until((total - 1) / group.fps + self.latency_s))
            else:
                await group.wait_change(s.timeline.changed().wait())

    def _has_node(self, s: LiveStream, fps: int, i: int) -> bool:
        n = self.rates.motion_fps
        return (i * n // fps) // n in s.timeline.nodes

    def _reached(self, s: LiveStream, fps: int, i: int) -> int:
        """The first frame from ``i`` on that a counting pacer would not have passed yet: not due (music
        before its time + latency), or its node not chosen, or past the stream's end."""
        pos = s.music.position()
        due = max(i, math.floor((pos - self.latency_s) * fps) + 1)  # then made exact by the pacer's own test
        while due > i and not pos >= (due - 1) / fps + self.latency_s:
            due -= 1
        while pos >= due / fps + self.latency_s:
            due += 1
        t = (i * self.rates.motion_fps // fps) // self.rates.motion_fps
        while t in s.timeline.nodes:
            t += 1
        j = min(due, t * fps)
        total = s.timeline.n_frames(fps)
        return max(i, j if total is None else min(j, total))

    def _progress(self, s: LiveStream, fps: int, t: int) -> None:
        """Pacer ``fps`` needs no node before ``t`` any more: drop those every pacer has passed."""
        if s.progress.get(fps) != t:
            s.progress[fps] = t
            if len(s.progress) == len(self.groups):
                s.timeline.trim(min(s.progress.values()))

    # ------------------------------------------------------------------ status
    def status(self, s: LiveStream | None, state: str, t: float, duration_s: float | None = None,
               detail: str = "") -> None:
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
