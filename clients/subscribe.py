"""The Python client library: ``async for frame in subscribe(url)``, typed frames, reconnects, missed frames."""

from __future__ import annotations

import asyncio
import logging
import random
import re
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass
from urllib.parse import parse_qs, urlencode, urlsplit, urlunsplit

import numpy as np
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus, InvalidURI

from engine.errors import ConfigError
from engine.wire import POSE_FPS, Hello, Pose, Status, VersionError, WireError, from_wire

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Frame:
    """One pose frame as a client sees it (arrays are read-only float32 views on the message)."""

    seq: int  # per frame rate, counted by the server from its start
    t: float  # music time, seconds from the stream's start
    frame: int  # index within the stream at this fps
    stream: int  # the stream's id (a new stream restarts t and frame at 0)
    sent: float  # server's Unix time when sent
    received: float  # this side's Unix time when received
    positions: np.ndarray  # (J, 3) world joint positions, metres, y up, right-handed (hello.joint_names)
    rotations: np.ndarray  # (B, 4) local bone rotations, quaternions (x, y, z, w) (hello.bone_names)
    beat: bool  # a motion beat of the dance falls on this frame
    music_beat: bool  # a beat of the music falls on this frame
    missed: int  # frames missed just before this one (0: none)
    hello: Hello  # what the connection announced: skeleton, bones, rest pose, fps
    url: str  # the server it came from
    hearing: str = "music"  # what the room's listener heard for this second: music, speech or quiet
    dancing: bool = True  # a dance frame (False: the idle between songs)

    @property
    def latency_s(self) -> float:
        """Receive time minus send time (meaningful when both clocks agree, e.g. on one machine)."""
        return self.received - self.sent

    @property
    def root(self) -> np.ndarray:
        """(3,) the root joint's world position (the hips bone's head)."""
        return self.positions[self.hello.parents.index(-1)]


DEFAULT_FPS = 20
FATAL_STATUS = {401: "give the server's --subscriber-token as ?token=T", 403: "this origin or address is refused"}
"""HTTP answers to a subscription that retrying cannot change, with what to do instead."""
_PATH_OK = re.compile(r"^[A-Za-z0-9._~/%-]*$")


def pose_url(url: str, fps: int | None = None, default_fps: int = DEFAULT_FPS) -> str:
    """ws://HOST:PORT/poses?fps=N from a server address (http(s) is taken as ws(s); the path defaults to /poses).

    The frame rate is ``fps``, or the address's own ``fps=`` (e.g. the address the server prints), else
    ``default_fps``;
    ConfigError when both are given and differ, for a rate the server does not send, a port out of range or a
    path with characters a room name cannot have."""
    parts = urlsplit(url if "://" in url else f"ws://{url}")
    scheme = {"http": "ws", "https": "wss"}.get(parts.scheme, parts.scheme)
    if scheme not in ("ws", "wss"):
        raise ConfigError(f"not a WebSocket address: {url}")
    try:
        parts.port  # noqa: B018 - raises for a port out of range
    except ValueError as exc:
        raise ConfigError(f"{url}: {exc}") from exc
    if not parts.hostname:
        raise ConfigError(f"{url}: no host")
    path = parts.path if parts.path not in ("", "/") else "/poses"
    if not _PATH_OK.match(path):
        raise ConfigError(f"{url}: the path {path!r} has characters no room name has (letters, digits, '-', '_')")
    query = parse_qs(parts.query)
    asked = query.get("fps", [None])[-1]
    if asked is not None and not asked.isdigit():
        raise ConfigError(f"{url}: fps={asked} is not a number")
    if asked is not None and fps is not None and int(asked) != fps:
        raise ConfigError(f"{url} asks for fps={asked} and the command for {fps}: give one")
    rate = fps if fps is not None else int(asked) if asked is not None else default_fps
    if rate not in POSE_FPS:
        raise ConfigError(f"fps must be one of {', '.join(map(str, POSE_FPS))}, got {rate}")
    query["fps"] = [str(rate)]
    return urlunsplit((scheme, parts.netloc, path, urlencode(query, doseq=True), ""))


def url_fps(url: str) -> int:
    """The frame rate a ``pose_url`` asks for."""
    return int(parse_qs(urlsplit(url).query)["fps"][-1])


class Subscription:
    """An async iterator of Frames from one of ``urls`` (tried in turn), reconnecting with exponential back-off.

    ``hello`` and ``status`` hold the latest of each; ``missed`` counts frames lost to seq gaps (a slow
    client, or a reconnect to the same server); ``connections`` counts the connections made.
    ``stop_on_end``: the iteration ends after the stream's ``ended`` (or ``lost``) status.
    ``retries``: failed connection attempts in a row before giving up (None: never give up); an answer no retry
    can change (HTTP 401 or 403, another protocol version) gives up at once. ``fps`` and ``default_fps``: see
    ``pose_url`` (every address must ask for the same rate).
    """

    def __init__(self, urls: str | Sequence[str], fps: int | None = None, *, default_fps: int = DEFAULT_FPS,
                 stop_on_end: bool = False,
                 backoff_s: tuple[float, float] = (0.25, 8.0), retries: int | None = None,
                 open_timeout_s: float = 10.0, on_status: Callable[[Status], None] | None = None) -> None:
        raw = [urls] if isinstance(urls, str) else list(urls)
        if not raw:
            raise ConfigError("no server address given")
        self.urls = [pose_url(u, fps, default_fps) for u in raw]
        rates = {url_fps(u) for u in self.urls}
        if len(rates) > 1:
            raise ConfigError(f"the addresses ask for different frame rates ({', '.join(map(str, sorted(rates)))})")
        self.fps = rates.pop()
        self.stop_on_end = stop_on_end
        self.backoff_s = backoff_s
        self.retries = retries
        self.open_timeout_s = open_timeout_s
        self.on_status = on_status
        self.hello: Hello | None = None
        self.status: Status | None = None
        self.url: str | None = None
        self.frames = 0
        self.missed = 0
        self.connections = 0
        self.connected = asyncio.Event()
        self._closed = asyncio.Event()
        self._last: tuple[str, int] | None = None  # (url, seq) of the last frame
        self._ws: ClientConnection | None = None
        self._close_task: asyncio.Task[None] | None = None

    @property
    def reconnects(self) -> int:
        """Connections made after the first one."""
        return max(0, self.connections - 1)

    def close(self) -> None:
        """End the iteration (from another task): closes the connection; a back-off wait ends at once."""
        self._closed.set()
        if self._ws is not None:
            self._close_task = asyncio.get_running_loop().create_task(self._ws.close())

    def __aiter__(self) -> AsyncIterator[Frame]:
        return self._frames()

    async def _frames(self) -> AsyncIterator[Frame]:
        failures = 0
        attempt = 0
        while not self._closed.is_set():
            url = self.urls[attempt % len(self.urls)]
            attempt += 1
            try:
                async with connect(url, compression=None, max_size=2 ** 24, open_timeout=self.open_timeout_s,
                               close_timeout=1.0) as ws:
                    first = from_wire(await ws.recv())
                    if not isinstance(first, Hello):
                        raise WireError(f"expected a hello message first, got {first.TYPE}")
                    hello = first
                    self.hello, self.url = hello, url
                    self.connections += 1
                    failures = 0
                    self.connected.set()
                    log.info("subscribed to %s (%d joints, %d bones)", url, len(hello.joint_names),
                             len(hello.bone_names))
                    self._ws = ws
                    try:
                        async for data in ws:
                            msg = from_wire(data)
                            if isinstance(msg, Pose):
                                yield self._frame(msg, hello, url)
                            elif isinstance(msg, Status):
                                self.status = msg
                                if self.on_status is not None:
                                    self.on_status(msg)
                                if self.stop_on_end and msg.state in ("ended", "lost"):
                                    return
                            if self._closed.is_set():
                                return
                    finally:
                        self._ws = None
                if self._closed.is_set():
                    return
                raise ConnectionError("the server closed the connection")
            except (ConnectionClosed, OSError, InvalidHandshake, InvalidURI, TimeoutError, WireError) as exc:
                self.connected.clear()
                failures += 1
                fatal = _cannot_heal(exc)
                if fatal is not None and len(self.urls) == 1:
                    raise ConfigError(f"cannot subscribe to {url}: {exc} ({fatal})") from exc
                if self.retries is not None and failures > self.retries:
                    raise ConfigError(f"cannot subscribe to {', '.join(self.urls)}: {exc}") from exc
                delay = min(self.backoff_s[1], self.backoff_s[0] * 2 ** (failures - 1) * random.uniform(0.8, 1.2))
                log.warning("%s: %s; retrying in %.1f s", url, exc, delay)
                try:
                    await asyncio.wait_for(self._closed.wait(), delay)
                except TimeoutError:
                    pass

    def _frame(self, msg: Pose, hello: Hello, url: str) -> Frame:
        gap = 0
        if self._last is not None and self._last[0] == url and msg.seq > self._last[1]:
            gap = msg.seq - self._last[1] - 1
        self._last = (url, msg.seq)
        self.missed += gap
        self.frames += 1
        return Frame(seq=msg.seq, t=msg.t, frame=msg.frame, stream=msg.stream, sent=msg.sent, received=time.time(),
                     positions=msg.positions, rotations=msg.rotations, beat=msg.beat, music_beat=msg.music_beat,
                     hearing=msg.hearing, dancing=msg.dancing,
                     missed=gap, hello=hello, url=url)


def _cannot_heal(exc: Exception) -> str | None:
    """What to do instead of retrying, for an error no retry can change (None: retry)."""
    if isinstance(exc, VersionError):
        return "the client and the server are of different releases: update the older one"
    if isinstance(exc, InvalidStatus):
        return FATAL_STATUS.get(exc.response.status_code)
    return None


def subscribe(urls: str | Sequence[str], fps: int | None = None, **options: object) -> Subscription:
    """``async for frame in subscribe("ws://127.0.0.1:8765/poses"): ...`` (see Subscription for options)."""
    return Subscription(urls, fps, **options)  # type: ignore[arg-type]
