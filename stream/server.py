"""The live server: WebSocket /poses and /ingest, HTTP /healthz and /metrics, start-up and graceful shutdown."""

from __future__ import annotations

import asyncio
import json
import logging
import socket
import time
from dataclasses import dataclass, field
from http import HTTPStatus
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import parse_qs, urlsplit

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from engine.choreographer import EngineConfig
from engine.errors import ConfigError
from engine.retarget import Rig, build_rig, has_rig
from engine.skeleton import Skeleton
from engine.wire import POSE_FPS, Hello

from .clock import Clock
from .fanout import CLOSE_GOING_AWAY, FanoutStats, Group, Subscriber
from .loader import Loaded
from .pipeline import Pipeline
from .sources import AudioSink, IngestGate
from .web import AUDIO_PATH, WEB_DIST, StaticFiles, audio_response
from .worker import EngineThread, warm_up

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServerConfig:
    """Where to listen and how the stream behaves."""

    host: str = "127.0.0.1"
    port: int = 8765  # 0: any free port
    latency_s: float = 0.0  # 0: live; >= FULL_LATENCY_S: identical to `choreograph dance`
    ingest: bool = False  # accept publishers on /ingest
    queue_frames: int = 32  # per-subscriber queue (latest frame wins)
    stall_s: float = 2.0  # a subscriber that makes no progress this long while frames wait is closed
    write_limit: int = 2 ** 15  # bytes buffered per connection before frames queue up
    close_timeout_s: float = 2.0
    hop_queue: int = 8  # hops waiting for the engine before sources must wait
    max_subscribers: int = 5000
    sndbuf: int | None = None  # kernel send buffer per subscriber (smaller: stalls show sooner); None: the OS's
    warm_up: bool = True
    web_root: Path | None = field(default_factory=lambda: WEB_DIST)  # the built viewer served at GET /; None: none

    def __post_init__(self) -> None:
        if self.latency_s < 0:
            raise ConfigError(f"latency must be >= 0 seconds, got {self.latency_s}")
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"port {self.port} is out of range")


class Source(Protocol):
    """What ``ChoreoServer.play`` accepts (ReplaySource, MicSource); a source with a ``path`` (a replayed
    file) has that file served at GET /audio."""

    kind: str
    overflows: int

    async def run(self, sink: AudioSink) -> None: ...


def library_rig(loaded: Loaded, stride: int = 10) -> Rig | None:
    """The bone rig of the library's skeleton (rest pose from its frames), or None when it cannot be mapped."""
    sk = loaded.library.skeleton
    if not has_rig(sk):
        log.warning("skeleton %s has no Dance with Melody joint names: poses go out without bone rotations", sk.name)
        return None
    return build_rig(sk, np.concatenate([j[::stride] for j in loaded.library.joints]))


def rest_offsets(loaded: Loaded, stride: int = 10) -> np.ndarray:
    """(J, 3) metres: each joint's offset from its parent, the per-axis median over the library's frames."""
    sk = loaded.library.skeleton
    joints = np.concatenate([j[::stride] for j in loaded.library.joints])
    off = np.zeros((sk.n_joints, 3), np.float32)
    for p, c in sk.edges():
        off[c] = np.median(joints[:, c] - joints[:, p], axis=0)
    return off


class ChoreoServer:
    """Loads nothing itself: give it a Loaded library+models; ``start`` warms up, then listens."""

    def __init__(self, loaded: Loaded, engine_cfg: EngineConfig | None = None, cfg: ServerConfig | None = None,
                 clock: Clock | None = None) -> None:
        engine_cfg = engine_cfg or EngineConfig()
        cfg = cfg or ServerConfig()
        self.loaded = loaded
        self.cfg = cfg
        self.clock = clock or Clock()
        self.rates = loaded.library.rates
        self.skeleton: Skeleton = loaded.library.skeleton
        self.offsets = rest_offsets(loaded)
        self.rig = library_rig(loaded)
        self.engine = EngineThread()
        self.groups = {f: Group(f) for f in POSE_FPS}
        self.stats = FanoutStats()
        self.pipeline = Pipeline(loaded.engine(engine_cfg), self.engine, self.clock, cfg.latency_s, self.groups,
                                 self.rates, cfg.hop_queue, self.rig)
        self.static = StaticFiles(cfg.web_root)
        self.audio_file: Path | None = None
        self.gate = IngestGate(self.pipeline) if cfg.ingest else None
        self.source: Source | None = None
        self.state = "starting"
        self.started_at = time.monotonic()
        self.ready_s: float | None = None
        self.warm_up_s = 0.0
        self._server: Server | None = None
        self._port: int | None = None
        self._source_task: asyncio.Task[None] | None = None
        self.ready = asyncio.Event()
        self.stopped = asyncio.Event()
        self._subs_changed = asyncio.Condition()

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        """Warm up the engine (in its thread), then accept connections."""
        if self.cfg.warm_up:
            chor = self.pipeline.dancer.chor
            self.warm_up_s = await self.engine.run(warm_up, chor, self.rates, 6, self.rig)
            log.info("warmed up in %.2f s", self.warm_up_s)
        self.pipeline.start()
        self._server = await serve(self._handler, self.cfg.host, self.cfg.port, process_request=self._http,
                                   compression=None, write_limit=self.cfg.write_limit,
                                   close_timeout=self.cfg.close_timeout_s, max_size=2 ** 22)
        self._port = int(self._server.sockets[0].getsockname()[1])
        self.state = "waiting"
        self.ready_s = time.monotonic() - self.started_at
        self.ready.set()

    @property
    def port(self) -> int:
        """The port listened on (the one the OS chose for port 0)."""
        assert self._port is not None, "server not started"
        return self._port

    def url(self, path: str = "/poses") -> str:
        host = self.cfg.host if ":" not in self.cfg.host else f"[{self.cfg.host}]"
        scheme = "ws" if path in ("/poses", "/ingest") or path.startswith("/poses?") else "http"
        return f"{scheme}://{host}:{self.port}{path}"

    def play(self, source: Source) -> asyncio.Task[None]:
        """Start feeding ``source`` (one at a time); the task ends when the source does."""
        if self._source_task is not None and not self._source_task.done():
            raise ConfigError("a source is already playing")
        self.source = source
        path = getattr(source, "path", None)
        self.audio_file = Path(path) if path is not None else None
        self._source_task = asyncio.get_running_loop().create_task(source.run(self.pipeline), name="source")
        return self._source_task

    async def stop(self) -> None:
        """Close every connection with 1001, stop the source and the engine; idempotent."""
        if self.stopped.is_set() or self.state == "stopping":
            await self.stopped.wait()
            return
        self.state = "stopping"
        log.info("stopping: closing %d subscriber(s)", self.n_subscribers)
        if self._source_task is not None:
            self._source_task.cancel()
            await asyncio.gather(self._source_task, return_exceptions=True)
        await self.pipeline.stop()
        if self._server is not None:
            self._server.close(close_connections=True, code=CLOSE_GOING_AWAY, reason="server shutting down")
            await self._server.wait_closed()
        await asyncio.get_running_loop().run_in_executor(None, self.engine.shutdown)
        self.stopped.set()

    # ------------------------------------------------------------------ HTTP
    def _http(self, connection: ServerConnection, request: Request) -> Response | None:
        url = urlsplit(request.path)
        if url.path == AUDIO_PATH:
            if self.audio_file is None:
                return _response(HTTPStatus.NOT_FOUND, "no audio: the server is not replaying a file\n")
            return audio_response(self.audio_file, request.headers.get("Range"))
        if url.path == "/healthz":
            return _response(HTTPStatus.OK, json.dumps(self.health()), "application/json")
        if url.path == "/metrics":
            return _response(HTTPStatus.OK, self.metrics_text(), "text/plain; version=0.0.4")
        if url.path == "/poses":
            if self.state != "waiting" and self.state != "streaming":
                return _response(HTTPStatus.SERVICE_UNAVAILABLE, f"server is {self.state}\n")
            if self.n_subscribers >= self.cfg.max_subscribers:
                return _response(HTTPStatus.SERVICE_UNAVAILABLE, "too many subscribers\n")
            fps = _query_fps(url.query)
            if fps is None:
                return _response(HTTPStatus.BAD_REQUEST, f"fps must be one of {', '.join(map(str, POSE_FPS))}\n")
            return None
        if url.path == "/ingest":
            if self.gate is None:
                return _response(HTTPStatus.FORBIDDEN, "this server does not take audio (start it with --ingest)\n")
            return None
        page = self.static.response(url.path)
        if page is not None:
            return page
        return _response(HTTPStatus.NOT_FOUND, "try /, /poses?fps=20|30|60, /ingest, /healthz or /metrics\n")

    async def _handler(self, ws: ServerConnection) -> None:
        assert ws.request is not None
        url = urlsplit(ws.request.path)
        if url.path == "/ingest" and self.gate is not None:
            await self.gate.handle(ws)
        elif url.path == "/poses":
            await self._subscribe(ws, _query_fps(url.query) or 20)

    async def _subscribe(self, ws: ServerConnection, fps: int) -> None:
        p = self.pipeline
        s = p.playing or p.current
        rig = self.rig
        hello = Hello(fps=fps, joint_names=self.skeleton.joint_names, parents=self.skeleton.parents,
                      rest_offsets=self.offsets, latency_s=self.cfg.latency_s, state=p.state,
                      skeleton=self.skeleton.name, source=self.source.kind if self.source else
                      ("ingest" if self.gate else ""), stream=s.id if s else 0,
                      epoch_t0=s.music.epoch_t0 if s else 0.0,
                      bone_names=rig.bone_names if rig else (), bone_parents=rig.bone_parents if rig else (),
                      bone_rest=rig.rest_heads.astype(np.float32) if rig else np.zeros((0, 3), np.float32),
                      floor_y=rig.floor_y if rig else 0.0, audio=AUDIO_PATH if self.audio_file else "")
        if self.cfg.sndbuf is not None:
            sock = ws.transport.get_extra_info("socket") if ws.transport is not None else None
            if sock is not None:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.cfg.sndbuf)
        try:
            await ws.send(hello.to_wire())
        except ConnectionClosed:
            return
        sub = Subscriber(ws, fps, self.stats, self.cfg.queue_frames, self.cfg.stall_s, self.cfg.write_limit)
        sub.start()
        group = self.groups[fps]
        group.subs.add(sub)
        self.stats.subscribers_total += 1
        await self._notify_subscribers()
        try:
            async for _ in ws:  # subscribers send nothing we need; reading notices the close
                pass
        except ConnectionClosed:
            pass
        finally:
            group.subs.discard(sub)
            await sub.finish()
            await self._notify_subscribers()

    async def _notify_subscribers(self) -> None:
        async with self._subs_changed:
            self._subs_changed.notify_all()

    async def wait_subscribers(self, n: int) -> None:
        """Wait until at least ``n`` subscribers are connected (and past their hello)."""
        async with self._subs_changed:
            await self._subs_changed.wait_for(lambda: self.n_subscribers >= n)

    # ------------------------------------------------------------------ health and metrics
    @property
    def n_subscribers(self) -> int:
        return sum(len(g.subs) for g in self.groups.values())

    def overflows(self) -> int:
        return int(getattr(self.source, "overflows", 0))

    def health(self) -> dict[str, Any]:
        p = self.pipeline
        s = p.playing or p.current
        state = self.state if self.state in ("starting", "stopping") else p.state
        return {"state": state, "music_time_s": p.music_time(), "stream": s.id if s else 0,
                "source": self.source.kind if self.source else ("ingest" if self.gate else None),
                "latency_s": self.cfg.latency_s, "hop_compute_ms": self.engine.percentiles(),
                "hops": self.engine.hops, "subscribers": self.n_subscribers,
                "subscribers_by_fps": {str(f): len(g.subs) for f, g in self.groups.items()},
                "frames_sent": self.stats.frames_sent, "frames_dropped": self.stats.frames_dropped,
                "subscribers_closed_stalled": self.stats.closed_stalled, "audio_overflows": self.overflows(),
                "predicted_mel_frames": p.predicted_frames, "streams": p.streams_started,
                "ready_s": None if self.ready_s is None else round(self.ready_s, 3),
                "audio": None if self.audio_file is None else {
                    "path": AUDIO_PATH, "name": self.audio_file.name, "speed": self.clock.rate,
                    "loop": bool(getattr(self.source, "loop", False))},
                "uptime_s": round(time.monotonic() - self.started_at, 3)}

    def metrics_text(self) -> str:
        h = self.health()
        q = h["hop_compute_ms"]
        lines = [
            "# HELP choreograph_up 1 while the server accepts connections.", "# TYPE choreograph_up gauge",
            f"choreograph_up {1 if h['state'] in ('waiting', 'streaming') else 0}",
            "# HELP choreograph_streaming 1 while a stream is being danced.", "# TYPE choreograph_streaming gauge",
            f"choreograph_streaming {1 if h['state'] == 'streaming' else 0}",
            "# HELP choreograph_music_time_seconds Music time of the current stream.",
            "# TYPE choreograph_music_time_seconds gauge", f"choreograph_music_time_seconds {h['music_time_s']}",
            "# HELP choreograph_hop_compute_seconds Engine time per hop (recent hops).",
            "# TYPE choreograph_hop_compute_seconds summary",
        ]
        for name, key in (("0.5", "p50_ms"), ("0.99", "p99_ms")):
            v = q[key]
            lines.append(f'choreograph_hop_compute_seconds{{quantile="{name}"}} '
                         f"{'NaN' if v is None else v / 1000.0}")
        lines.append(f"choreograph_hop_compute_seconds_count {h['hops']}")
        counters = (("hops_total", "hops", "Hops the engine processed."),
                    ("frames_sent_total", "frames_sent", "Pose frames written to subscribers."),
                    ("frames_dropped_total", "frames_dropped", "Pose frames a slow subscriber missed."),
                    ("subscribers_closed_stalled_total", "subscribers_closed_stalled",
                     "Subscribers closed for not reading."),
                    ("audio_overflows_total", "audio_overflows", "Audio blocks lost on input."),
                    ("streams_total", "streams", "Streams begun."),
                    ("predicted_mel_frames_total", "predicted_mel_frames", "Mel frames predicted, not heard."))
        for name, key, help_ in counters:
            lines += [f"# HELP choreograph_{name} {help_}", f"# TYPE choreograph_{name} counter",
                      f"choreograph_{name} {h[key]}"]
        lines += ["# HELP choreograph_subscribers Connected pose subscribers.", "# TYPE choreograph_subscribers gauge"]
        lines += [f'choreograph_subscribers{{fps="{f}"}} {n}' for f, n in h["subscribers_by_fps"].items()]
        return "\n".join(lines) + "\n"


def _query_fps(query: str) -> int | None:
    vals = parse_qs(query).get("fps", ["20"])
    try:
        fps = int(vals[-1])
    except ValueError:
        return None
    return fps if fps in POSE_FPS else None


def _response(status: HTTPStatus, body: str, content_type: str = "text/plain; charset=utf-8") -> Response:
    data = body.encode()
    headers = Headers([("Content-Type", content_type), ("Content-Length", str(len(data))),
                       ("Cache-Control", "no-store"), ("Connection", "close")])
    return Response(status.value, status.phrase, headers, data)
