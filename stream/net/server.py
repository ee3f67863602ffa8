"""The live server: WebSocket /poses and /ingest, HTTP /healthz and /metrics, start-up and graceful shutdown."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import time
from collections.abc import Awaitable, Callable
from http import HTTPStatus
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode
from websockets.http11 import Request, Response

from engine.choreography.choreographer import EngineConfig
from engine.choreography.live import check_mode
from engine.errors import ConfigError
from engine.motion.bones import Rig
from engine.motion.skeleton import Skeleton
from engine.wire import POSE_FPS, Hello

from ..live.clock import Clock
from ..live.sources import Source
from ..storage.loader import Loaded
from .admission import Admission, fps_refusal
from .config import ServerConfig
from .fanout import attend, query_fps, set_sndbuf
from .prometheus import server_text
from .room import Avatar, Room
from .security import install_redaction
from .starting import EarlyListener
from .urls import DEFAULT_ROOM, address, audio_path, check_room_name, room_path
from .web import StaticFiles, audio_response, text_response

log = logging.getLogger(__name__)


def library_rig(loaded: Loaded) -> Rig | None:
    """The bone rig of the library's skeleton (``Loaded.rig``, worked out once per load), or None."""
    return loaded.rig


def rest_offsets(loaded: Loaded, stride: int = 10) -> np.ndarray:
    """(J, 3) metres: each joint's offset from its parent, the per-axis median over the library's frames."""
    sk = loaded.library.skeleton
    joints = np.concatenate([j[::stride] for j in loaded.library.joints])
    off = np.zeros((sk.n_joints, 3), np.float32)
    for p, c in sk.edges():
        off[c] = np.median(joints[:, c] - joints[:, p], axis=0)
    return off


RoomListener = Callable[[Room, bool], None]
"""Called with (room, True) once a room has started and (room, False) when it is being removed."""


class ChoreoServer:
    """Loads nothing itself: give it a Loaded library+models; ``start`` warms up, then listens.

    Hosts rooms: the default one (paths without a name: /poses, /ingest, /audio) exists from the start;
    ``add_room`` / ``remove_room`` start and stop others while the rest run (/poses/NAME, /ingest/NAME)."""

    def __init__(self, loaded: Loaded, engine_cfg: EngineConfig | None = None, cfg: ServerConfig | None = None,
                 clock: Clock | None = None) -> None:
        self.engine_cfg = engine_cfg or EngineConfig()
        cfg = cfg or ServerConfig()
        self.loaded = loaded
        self.cfg = cfg
        self.clock = clock or Clock()
        self.rates = loaded.library.rates
        self.skeleton: Skeleton = loaded.library.skeleton
        self.offsets = rest_offsets(loaded)
        self.rig = library_rig(loaded)
        self.avatar = Avatar(self.skeleton, self.offsets, self.rig)
        self.admission = Admission(cfg, "server", cfg.token, cfg.max_ingest_message)
        self.rooms: dict[str, Room] = {}
        self.default = self._make_room(DEFAULT_ROOM, cfg.ingest)
        self.rooms[DEFAULT_ROOM] = self.default
        self.room_listeners: list[RoomListener] = []
        self.setting_listeners: list[Callable[[Room], None]] = []  # told after a room's style or mode changed
        self.health_extras: dict[str, Callable[[], dict[str, Any]]] = {}  # e.g. "broker": the broker link's figures
        self.static = StaticFiles(cfg.web_root)
        self.state = "starting"
        self.started_at = time.monotonic()
        self.ready_s: float | None = None
        self._server: Server | None = None
        self._port: int | None = None
        self._room_tasks: set[asyncio.Task[Any]] = set()
        self._retirers: dict[str, asyncio.Task[None]] = {}  # per on-demand room: its close after the idle deadline
        self._adding: dict[str, asyncio.Future[Room]] = {}
        self.ready = asyncio.Event()
        self.stopped = asyncio.Event()
        self._subs_changed = asyncio.Condition()

    def _make_room(self, name: str, ingest: bool, latency_s: float | None = None, on_demand: bool = False,
                   style: str | None = None, mode: str | None = None) -> Room:
        cfg = self.engine_cfg if style is None else dataclasses.replace(self.engine_cfg, style=style)
        if mode is not None:
            cfg = dataclasses.replace(cfg, mode=check_mode(mode))
        return Room(name, self.loaded.choreographer(cfg), self.avatar, self.clock,
                    self.cfg.latency_s if latency_s is None else latency_s, ingest, self.rates, self.cfg.hop_queue,
                    on_demand, self.cfg.lead_s, self.loaded.listener)

    def hello(self, fps: int, room: str = DEFAULT_ROOM) -> Hello:
        return self.rooms[room].hello(fps)

    # ------------------------------------------------------------------ lifecycle
    async def start(self, early: EarlyListener | None = None) -> None:
        """Warm up the engine (in its thread), then accept connections.

        ``early``: the listener that has answered on the bound socket since start-up (``state: starting``);
        the server takes that socket over once warm, so the port never closes in between."""
        install_redaction()
        if early is not None:
            early.set_phase("warming up the engine", "one short stream through the whole hop path")
        await self.default.start(self.cfg.warm_up)
        where: dict[str, Any] = ({"sock": early.sock} if early is not None else
                                 {"host": self.cfg.host, "port": self.cfg.port})
        self._server = await serve(self._handler, process_request=self._http, **self.admission.serve_options(),
                                   **where)
        if early is not None:
            await early.close()
        self._port = int(self._server.sockets[0].getsockname()[1])
        self.state = "waiting"
        self.ready_s = time.monotonic() - self.started_at
        self._announce(self.default, True)
        self.ready.set()

    @property
    def port(self) -> int:
        """The port listened on (the one the OS chose for port 0)."""
        assert self._port is not None, "server not started"
        return self._port

    def url(self, path: str = "/poses") -> str:
        return address(self.cfg.host, self.port, path)

    def play(self, source: Source, room: str = DEFAULT_ROOM) -> asyncio.Task[None]:
        """Start feeding ``source`` into ``room`` (one at a time per room); the task ends when the source does."""
        return self.rooms[room].play(source)

    async def add_room(self, name: str, source: Source | None = None, ingest: bool = False,
                       latency_s: float | None = None, on_demand: bool = False, style: str | None = None,
                       mode: str | None = None) -> Room:
        """Start room ``name`` (warmed up before anyone can join it) while the others run; plays ``source``;
        ``style``: its own style setting (None: the server's), ConfigError for one the library lacks; ``mode``:
        its own mode (auto, dance, idle; None: the server's)."""
        check_room_name(name)
        if name in self.rooms:
            raise ConfigError(f"room {name} already exists")
        if name in self._adding:
            return await asyncio.shield(self._adding[name])
        if len(self.rooms) + len(self._adding) >= self.cfg.max_rooms:
            raise ConfigError(f"this server hosts at most {self.cfg.max_rooms} rooms")
        fut: asyncio.Future[Room] = asyncio.get_running_loop().create_future()
        self._adding[name] = fut
        try:
            room = self._make_room(name, ingest, latency_s, on_demand, style, mode)
            await room.start(self.cfg.warm_up)
            self.rooms[name] = room
            if source is not None:
                room.play(source)
            log.info("room %s started (%s)", name, room.source_kind or "no source")
            self._announce(room, True)
            fut.set_result(room)
            return room
        except BaseException as exc:
            fut.set_exception(exc)
            fut.exception()  # retrieved: nobody else may be waiting
            raise
        finally:
            del self._adding[name]

    async def remove_room(self, name: str) -> None:
        """Stop room ``name``: its source and engine stop, its subscribers are closed with 1001."""
        if name == DEFAULT_ROOM:
            raise ConfigError("the default room lives as long as the server")
        room = self.rooms.pop(name, None)
        if room is None:
            raise ConfigError(f"no room {name}")
        self._announce(room, False)
        await room.stop(CloseCode.GOING_AWAY, "room closed")
        await self._notify_subscribers()
        log.info("room %s stopped", name)

    def _announce(self, room: Room, added: bool) -> None:
        for listener in list(self.room_listeners):
            try:
                listener(room, added)
            except Exception:  # a listener's bug must not stop a room
                log.exception("room listener failed for %s", room.name)

    async def stop(self) -> None:
        """Close every connection with 1001, stop every room's source and engine; idempotent."""
        if self.stopped.is_set() or self.state == "stopping":
            await self.stopped.wait()
            return
        self.state = "stopping"
        log.info("stopping: closing %d subscriber(s)", self.n_subscribers)
        for t in list(self._room_tasks):
            t.cancel()
        await asyncio.gather(*self._room_tasks, return_exceptions=True)
        for room in list(self.rooms.values()):
            self._announce(room, False)
            await room.stop(CloseCode.GOING_AWAY, "server shutting down")
        if self._server is not None:
            self._server.close(close_connections=True, code=CloseCode.GOING_AWAY, reason="server shutting down")
            await self._server.wait_closed()
        self.stopped.set()

    # ------------------------------------------------------------------ HTTP
    def _http(self, connection: ServerConnection, request: Request) -> Response | Awaitable[Response] | None:
        url = urlsplit(request.path)
        head, name = room_path(url.path)
        if head in ("poses", "ingest", "audio") and name is None:
            return text_response(HTTPStatus.NOT_FOUND, f"use /{head} or /{head}/ROOM\n")
        if head == "audio":
            room = self.rooms.get(name or "")
            if room is None or room.audio_file is None:
                return text_response(HTTPStatus.NOT_FOUND, "no audio: this room is not replaying a file\n")
            # the file is read in a worker thread: a large file must not stall the frames of every room
            return asyncio.to_thread(audio_response, room.audio_file, request.headers.get("Range"))
        if url.path == "/healthz":
            return text_response(HTTPStatus.OK, json.dumps(self.health()), "application/json")
        if url.path == "/metrics":
            return text_response(HTTPStatus.OK, self.metrics_text(), "text/plain; version=0.0.4")
        for key in ("style", "mode"):
            if url.path.startswith("/rooms/") and url.path.endswith(f"/{key}"):
                return self._setting_request(request, url.path[len("/rooms/"): -len(key) - 1], url.query, key)
        if url.path == "/rooms":
            return text_response(HTTPStatus.OK, json.dumps({n: r.health() for n, r in self.rooms.items()}),
                             "application/json")
        if head in ("poses", "ingest"):
            return self._check_ws(connection, request, head, name or "", url.query)
        page = self.static.response(url.path)
        if page is not None:
            return page
        return text_response(HTTPStatus.NOT_FOUND, "try /, /poses[/ROOM]?fps=20|30|60, /ingest[/ROOM], /rooms, "
                                               "/healthz or /metrics\n")

    async def _setting_request(self, request: Request, name: str, query: str, key: str) -> Response:
        """``GET /rooms/ROOM/KEY``: the room's setting (``style``: the style and the family it dances; ``mode``:
        auto, dance or idle, what it hears and whether it dances); ``POST /rooms/ROOM/KEY?KEY=V`` with the
        publisher token: change it, from the room's next node. 401 without the token, 400 for a value it does not
        know: the stream is unchanged in both."""
        room = self.rooms.get(name)
        if room is None:
            return text_response(HTTPStatus.NOT_FOUND, f"no room {name}\n")
        setter = room.set_style if key == "style" else room.set_mode
        health = room.style_health if key == "style" else room.listening_health
        if request.method == "POST":
            refused = self.admission.authorize(request.headers, query, f"a {key} change for room {name}")
            if refused is not None:
                return refused
            want = parse_qs(query).get(key)
            if not want:
                return text_response(HTTPStatus.BAD_REQUEST, f"give the {key}: POST /rooms/ROOM/{key}?{key}=V\n")
            try:
                await setter(want[-1])
            except ConfigError as exc:
                return text_response(HTTPStatus.BAD_REQUEST, f"{exc}\n")
            for listener in list(self.setting_listeners):  # e.g. the broker link: relays' hellos say it at once
                listener(room)
        elif request.method != "GET":
            return text_response(HTTPStatus.METHOD_NOT_ALLOWED, "GET or POST\n", extra=[("Allow", "GET, POST")])
        return text_response(HTTPStatus.OK, json.dumps({"room": name, **health()}), "application/json")

    def _check_ws(self, connection: ServerConnection, request: Request, head: str, name: str,
                  query: str) -> Response | None:
        ready = self.state in ("waiting", "streaming")
        room = self.rooms.get(name)
        if head == "ingest":
            refused = self.admission.publisher(connection, request.headers, query, self.state, ready)
            if refused is not None:
                return refused
            if room is None and self.cfg.rooms_on_demand:
                try:
                    check_room_name(name)
                except ConfigError as exc:  # refused before the upgrade: a 1013 "try again" would never work
                    return text_response(HTTPStatus.BAD_REQUEST, f"{exc}\n")
                if name in self._adding or len(self.rooms) < self.cfg.max_rooms:
                    return None  # the handler creates it
            if room is None:
                return text_response(HTTPStatus.NOT_FOUND, f"no room {name}\n")
            if room.gate is None:
                return text_response(HTTPStatus.FORBIDDEN, "this room does not take audio (start it with --ingest)\n")
            return None
        refused = self.admission.subscriber(request.headers, query, self.state, ready, self.n_subscribers)
        if refused is not None:
            return refused
        if room is None:
            return text_response(HTTPStatus.NOT_FOUND, f"no room {name}\n")
        return fps_refusal(query)

    async def _handler(self, ws: ServerConnection) -> None:
        assert ws.request is not None
        url = urlsplit(ws.request.path)
        head, name = room_path(url.path)
        assert name is not None  # _http lets only /poses[/ROOM] and /ingest[/ROOM] through
        room = self.rooms.get(name)
        if head == "ingest":
            if room is None:
                room = await self._room_on_demand(ws, name)
                if room is None:
                    return
            if room.gate is not None:
                retire = self._retirers.pop(name, None)
                if retire is not None:  # a publisher came back before the deadline: the room stays
                    retire.cancel()
                await room.gate.handle(ws)
                if room.on_demand and not room.closed and room.gate.publisher is None and name not in self._retirers:
                    self._retirers[name] = self._track(self._retire_when_idle(room))
        elif head == "poses" and room is not None:
            await self._subscribe(ws, room, query_fps(url.query) or 20)

    def _track(self, coro: Any) -> asyncio.Task[Any]:
        """Run ``coro`` as a task the server keeps (and cancels on stop)."""
        task = asyncio.get_running_loop().create_task(coro)
        self._room_tasks.add(task)
        task.add_done_callback(self._room_tasks.discard)
        return task

    async def _retire_when_idle(self, room: Room) -> None:
        """Close an on-demand room once its stream has played out and no publisher came back for
        ``room_idle_s`` (a publisher starts a room, and stopping publishing stops it). One per room at a time
        (``_retirers``): a publisher that connects cancels it, and the next one to leave starts the deadline again;
        past the deadline it no longer can."""
        try:
            await room.pipeline.wait_idle()
            await asyncio.sleep(self.cfg.room_idle_s)  # a deadline for a returning publisher, not a poll
        finally:
            if self._retirers.get(room.name) is asyncio.current_task():
                del self._retirers[room.name]
        if (not room.closed and self.rooms.get(room.name) is room and room.gate is not None
                and room.gate.publisher is None and room.pipeline.state == "waiting"):
            log.info("room %s: no publisher for %g s, closing it", room.name, self.cfg.room_idle_s)
            await self.remove_room(room.name)

    async def _room_on_demand(self, ws: ServerConnection, name: str) -> Room | None:
        task = self._track(self.add_room(name, ingest=True, on_demand=True))
        try:
            return await asyncio.shield(task)
        except ConfigError as exc:
            await ws.close(CloseCode.TRY_AGAIN_LATER, str(exc)[:120])
            return None

    async def _subscribe(self, ws: ServerConnection, room: Room, fps: int) -> None:
        set_sndbuf(ws, self.cfg.sndbuf)
        try:
            await ws.send(room.hello(fps).to_wire())
        except ConnectionClosed:
            return
        await attend(ws, room.groups[fps], room.stats, self.cfg, self._notify_subscribers)

    async def _notify_subscribers(self) -> None:
        async with self._subs_changed:
            self._subs_changed.notify_all()

    async def wait_subscribers(self, n: int) -> None:
        """Wait until at least ``n`` subscribers are connected (and past their hello), over all rooms."""
        async with self._subs_changed:
            await self._subs_changed.wait_for(lambda: self.n_subscribers >= n)

    # ------------------------------------------------------------------ health and metrics
    @property
    def n_subscribers(self) -> int:
        return sum(r.n_subscribers for r in self.rooms.values())

    @property
    def refused(self) -> dict[str, int]:
        """Connections refused so far, by reason (``admission.REFUSAL_REASONS``)."""
        return self.admission.refused

    def health(self) -> dict[str, Any]:
        """The default room's state at the top level (as before rooms), totals over rooms, and each room."""
        d = {**self.default.health(), "audio": self._audio_health(self.default)}
        rooms = {n: (d if r is self.default else {**r.health(), "audio": self._audio_health(r)})
                 for n, r in self.rooms.items()}
        state = self.state if self.state in ("starting", "stopping") else d["state"]
        totals = {k: sum(r[k] for r in rooms.values())
                  for k in ("subscribers", "frames_sent", "frames_dropped", "subscribers_closed_stalled")}
        return {**d, **totals, "state": state, "ready_s": None if self.ready_s is None else round(self.ready_s, 3),
                "refused": dict(self.refused), "rooms": rooms, **{k: f() for k, f in self.health_extras.items()},
                "uptime_s": round(time.monotonic() - self.started_at, 3)}

    def _audio_health(self, room: Room) -> dict[str, Any] | None:
        """The file a room replays, for a page that plays it in sync: its path here, name, speed and looping."""
        audio, source = room.audio_file, room.source
        if audio is None:
            return None
        return {"path": audio_path(room.name), "name": audio.name, "speed": self.clock.rate,
                "loop": source is not None and source.loop}

    def metrics_text(self) -> str:
        by_fps = {str(f): sum(len(r.groups[f].subs) for r in self.rooms.values()) for f in POSE_FPS}
        return server_text(self.health(), by_fps)
