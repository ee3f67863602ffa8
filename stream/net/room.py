"""Rooms: one named performance each (its own source, worker, pipeline and subscriber groups)."""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from websockets.frames import CloseCode

from engine.choreography.choreographer import Choreographer
from engine.choreography.live import check_mode, warm_up
from engine.choreography.styles import parse_style
from engine.config import Rates
from engine.errors import ConfigError
from engine.models.listen import ListenerModel
from engine.motion.bones import Rig
from engine.motion.skeleton import Skeleton
from engine.wire import POSE_FPS, Hello

from ..live.clock import Clock
from ..live.pipeline import Pipeline
from ..live.sources import Source
from ..live.worker import Worker, timed
from ..timings import percentiles_ms
from .fanout import FanoutStats, Group
from .ingest import IngestGate
from .urls import audio_path, check_room_name

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Avatar:
    """What every room's hello tells about the figure: skeleton, rest offsets and the bone rig."""

    skeleton: Skeleton
    offsets: np.ndarray  # (J, 3) metres, each joint's offset from its parent
    rig: Rig | None


class Room:
    """One named performance: its own worker (the thread that owns its Choreographer), pipeline, subscriber
    groups (one per frame rate), fan-out counters, and either a source or an ingest gate (or both idle)."""

    def __init__(self, name: str, chor: Choreographer, avatar: Avatar, clock: Clock, latency_s: float,
                 ingest: bool, rates: Rates, hop_queue: int = 8, on_demand: bool = False, lead_s: float = 0.0,
                 listener: ListenerModel | None = None, mode: str | None = None) -> None:
        self.name = check_room_name(name)
        self.avatar = avatar
        self.latency_s = latency_s
        self.on_demand = on_demand  # made by a publisher's first connection, not by the operator
        self.rates = rates
        self.chor = chor  # owned by the worker: only ``worker.run`` calls touch it
        self.worker = Worker()
        self.groups = {f: Group(f) for f in POSE_FPS}
        self.stats = FanoutStats()
        self.listener = listener
        self.pipeline = Pipeline(chor, self.worker, clock, latency_s, dict(self.groups), rates, hop_queue, avatar.rig,
                                 lead_s, listener, mode)
        self.gate = IngestGate(self.pipeline) if ingest else None
        self.source: Source | None = None
        self.audio_file: Path | None = None
        self.warm_up_s = 0.0
        self.closed = False
        self._source_task: asyncio.Task[None] | None = None

    async def start(self, warm: bool = True) -> None:
        """Warm the engine up in its thread (JIT, first inference), then start the engine task."""
        if warm:
            _, self.warm_up_s, _ = await self.worker.run(timed, warm_up, self.chor, self.rates, 3, self.avatar.rig,
                                                         self.listener)
            log.info("room %s warmed up in %.2f s", self.name, self.warm_up_s)
        self.pipeline.start()

    def play(self, source: Source) -> asyncio.Task[None]:
        """Start feeding ``source`` (one at a time); the task ends when the source does."""
        if self._source_task is not None and not self._source_task.done():
            raise ConfigError(f"room {self.name}: a source is already playing")
        self.source = source
        self.audio_file = source.path
        self._source_task = asyncio.get_running_loop().create_task(source.run(self.pipeline),
                                                                   name=f"source-{self.name}")
        self._source_task.add_done_callback(self._source_done)
        return self._source_task

    def _source_done(self, task: asyncio.Task[None]) -> None:
        """A source that failed is said in the log (its task is not awaited by anyone while the room runs)."""
        if not task.cancelled() and task.exception() is not None:
            exc = task.exception()
            log.error("room %s: the source %s failed: %s", self.name, self.source_kind, exc, exc_info=exc)

    @property
    def source_kind(self) -> str:
        return self.source.kind if self.source else ("ingest" if self.gate else "")

    @property
    def n_subscribers(self) -> int:
        return sum(len(g.subs) for g in self.groups.values())

    def hello(self, fps: int) -> Hello:
        """The hello a subscriber at ``fps`` gets now (skeleton, bones, the current stream's id and epoch)."""
        p = self.pipeline
        s = p.stream
        a, rig = self.avatar, self.avatar.rig
        return Hello(fps=fps, joint_names=a.skeleton.joint_names, parents=a.skeleton.parents,
                     rest_offsets=a.offsets, latency_s=self.latency_s, state=p.state, skeleton=a.skeleton.name,
                     source=self.source_kind, stream=s.id if s else 0, epoch_t0=p.epoch_t0(),
                     bone_names=rig.bone_names if rig else (), bone_parents=rig.bone_parents if rig else (),
                     bone_rest=rig.rest_heads.astype(np.float32) if rig else np.zeros((0, 3), np.float32),
                     floor_y=rig.floor_y if rig else 0.0, audio=audio_path(self.name) if self.audio_file else "",
                     mode=p.dancer.mode)

    def health(self) -> dict[str, Any]:
        p = self.pipeline
        s = p.stream
        return {"state": p.state, "music_time_s": p.music_time(), "stream": s.id if s else 0,
                "source": self.source_kind or None, "latency_s": self.latency_s, "lead_s": p.lead_s,
                "hop_compute_ms": self.worker.percentiles(), "hop_cpu_ms": percentiles_ms(p.hop_cpu_ms),
                "hops": self.worker.hops,
                "subscribers": self.n_subscribers,
                "subscribers_by_fps": {str(f): len(g.subs) for f, g in self.groups.items()},
                "frames_sent": self.stats.frames_sent, "frames_dropped": self.stats.frames_dropped,
                "subscribers_closed_stalled": self.stats.closed_stalled,
                "audio_overflows": self.source.overflows if self.source else self.gate.overflows if self.gate else 0,
                "predicted_mel_frames": p.predicted_frames, "streams": p.streams_started,
                "samples_repaired": p.repaired(), "engine_failures": p.dancer.failures, "held_nodes": p.dancer.held,
                "device_failures": self.source.failures if self.source else 0,
                "publishers": self.gate.publishers_total if self.gate else 0, "on_demand": self.on_demand,
                **self.style_health(), **self.listening_health()}

    async def set_style(self, text: str) -> str:
        """Change the room's style (a genre, a family or auto) while it streams: ConfigError (naming the
        library's styles) for one it lacks; else handed to the worker, which applies it between two
        hops, so the next node is chosen with it and no frame is lost. Returns the setting as written."""
        ix = self.chor.index
        setting = parse_style(text, ix.genre, ix.family)
        await self.worker.run(self.chor.set_style, setting)
        log.info("room %s: style %s", self.name, setting.label)
        return setting.label

    async def set_mode(self, text: str) -> str:
        """The operator's mode (auto, dance or idle): ConfigError naming them for another; else handed to the
        worker, so the next node is chosen with it. Returns the mode."""
        mode = check_mode(text)
        await self.worker.run(self.pipeline.dancer.set_mode, mode)
        log.info("room %s: mode %s", self.name, mode)
        return mode

    def listening_health(self) -> dict[str, Any]:
        """What the room hears (its last node's), whether it dances, the mode, and the seconds streamed of each."""
        d = self.pipeline.dancer
        return {"mode": d.mode, "hearing": d.hearing.state, "hearing_confidence": round(d.hearing.confidence, 3),
                "dancing": d.dancing, "listener": self.listener is not None and d.can_idle,
                "seconds_heard": dict(self.pipeline.seconds_heard), "seconds_danced": self.pipeline.seconds_danced}

    def style_health(self) -> dict[str, Any]:
        """The style setting and the family the last hop danced (under auto: the one decided from the music)."""
        return {"style": self.chor.style_label, "style_family": self.chor.family}

    async def stop(self, code: int = CloseCode.GOING_AWAY, reason: str = "room closed") -> None:
        """Stop the source and the engine and close this room's subscribers with ``code``; idempotent."""
        if self.closed:
            return
        self.closed = True
        if self._source_task is not None:
            self._source_task.cancel()
            await asyncio.gather(self._source_task, return_exceptions=True)
        if self.gate is not None and self.gate.publisher is not None:
            await self.gate.publisher.close(code, reason)
        await self.pipeline.stop()
        subs = [s for g in self.groups.values() for s in g.subs]
        await asyncio.gather(*(s.ws.close(code, reason) for s in subs), return_exceptions=True)
        await asyncio.get_running_loop().run_in_executor(None, self.worker.shutdown)
