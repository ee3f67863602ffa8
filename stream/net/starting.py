"""The port answered at once: /healthz says `starting` (and what is being done) until the server takes over.

Imports only the standard library (and ``prometheus``, which does too), so `choreograph serve` binds its
port and answers before torch, librosa and the library load; ``ChoreoServer.start(early=...)`` then serves
on the very same socket."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import pickletools
import socket
import time
import zipfile
from collections.abc import Coroutine
from pathlib import Path
from typing import Any, TypeVar

from .prometheus import up_lines

log = logging.getLogger(__name__)
T = TypeVar("T")

LISTEN_BACKLOG = 1024
"""The listen queue (asyncio's default of 100 overflows on a burst of connects; each dropped SYN costs 1 s)."""

_REQUEST_LIMIT = 8192  # bytes of request line and headers read before answering
_REQUEST_TIMEOUT_S = 5.0


def run_event_loop(main: Coroutine[Any, Any, T]) -> T:
    """``asyncio.run(main)``, on uvloop's event loop when it is installed (``pip install choreograph-live[fast]``;
    its C transports write to sockets with less CPU per viewer-frame) unless CHOREOGRAPH_EVENT_LOOP=asyncio."""
    choice = os.environ.get("CHOREOGRAPH_EVENT_LOOP", "auto")
    if choice != "asyncio":
        try:
            import uvloop
        except ImportError:
            if choice == "uvloop":
                log.warning("CHOREOGRAPH_EVENT_LOOP=uvloop, but uvloop is not installed: using asyncio's loop")
        else:
            with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
                return runner.run(main)
    return asyncio.run(main)


def bind_socket(host: str, port: int, backlog: int = LISTEN_BACKLOG) -> socket.socket:
    """A listening TCP socket on ``host``:``port`` (port 0: any free one); OSError when it cannot bind.

    ``host`` "" (or "0.0.0.0"/"::") binds every address; a name that resolves to several addresses binds
    the first (IPv4 before IPv6)."""
    if host in ("", "::"):
        sock = socket.create_server(("", port), family=socket.AF_INET6, backlog=backlog, dualstack_ipv6=True) \
            if socket.has_dualstack_ipv6() else socket.create_server(("", port), backlog=backlog)
    else:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        infos.sort(key=lambda i: i[0] != socket.AF_INET)
        family, _, _, _, addr = infos[0]
        sock = socket.create_server(addr[:2], family=family, backlog=backlog)
    sock.setblocking(False)
    return sock


class EarlyListener:
    """Answers HTTP on a bound socket while the server loads and warms up.

    ``GET /healthz``: 200 JSON ``{"state": "starting", "phase", "detail", "progress", "uptime_s"}``;
    ``GET /metrics``: ``choreograph_up 0``; anything else (WebSocket upgrades included): 503 with
    ``Retry-After: 1`` (as the server answers while it is not ready). ``set_phase`` tells what is being done."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.started_at = time.monotonic()
        self.phase = "starting"
        self.detail = ""
        self.progress: float | None = None  # 0..1 within the phase, when known
        self.answered = 0
        self._server: asyncio.Server | None = None
        self._own: socket.socket | None = None

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    async def start(self) -> None:
        """Start answering (on a duplicate of the socket: closing this listener leaves the socket open)."""
        self._own = self.sock.dup()
        self._server = await asyncio.start_server(self._answer, sock=self._own)

    def set_phase(self, phase: str, detail: str = "", progress: float | None = None) -> None:
        if phase != self.phase:
            log.info("starting: %s%s", phase, f" ({detail})" if detail else "")
        self.phase, self.detail, self.progress = phase, detail, progress

    def health(self) -> dict[str, Any]:
        return {"state": "starting", "phase": self.phase, "detail": self.detail,
                "progress": None if self.progress is None else round(self.progress, 3),
                "uptime_s": round(time.monotonic() - self.started_at, 3)}

    async def close(self) -> None:
        """Stop answering; the socket itself stays open for the server that took it over."""
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None

    async def _answer(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), _REQUEST_TIMEOUT_S)
            if len(head) > _REQUEST_LIMIT:
                raise ValueError("request too large")
            parts = head.split(b"\r\n", 1)[0].split()
            path = parts[1].decode("latin-1").split("?", 1)[0] if len(parts) >= 2 else ""
            writer.write(self._response(path))
            self.answered += 1
            await writer.drain()
        except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, TimeoutError, ValueError,
                ConnectionError):
            pass
        finally:
            writer.close()
            try:
                await writer.wait_closed()
            except ConnectionError:
                pass

    def _response(self, path: str) -> bytes:
        if path == "/healthz":
            return _http(200, "OK", json.dumps(self.health()).encode(), "application/json")
        if path == "/metrics":
            body = ("\n".join(up_lines(False)) + "\n").encode()
            return _http(200, "OK", body, "text/plain; version=0.0.4")
        return _http(503, "Service Unavailable", f"server is starting ({self.phase})\n".encode(), "text/plain",
                     "Retry-After: 1\r\n")


def _http(code: int, reason: str, body: bytes, ctype: str, extra: str = "") -> bytes:
    return (f"HTTP/1.1 {code} {reason}\r\nContent-Type: {ctype}\r\nContent-Length: {len(body)}\r\n{extra}"
            f"Connection: close\r\n\r\n").encode() + body


def check_files_early(library: Path | None, models: Path | None) -> None:
    """What can be known about the library and model files without loading them (torch, numpy): each one
    is there and a whole zip archive, and each checkpoint says it is the right one. Raises the same errors
    as loading would (LibraryFormatError / CheckpointError, the file named), so a broken file fails before
    the port is bound; whatever this cannot see, loading still finds."""
    from engine.errors import CheckpointError, LibraryFormatError

    if library is not None:
        why = _zip_problem(library, ("header.npy",))
        if why:
            raise LibraryFormatError(f"{library}: {why}")
    if models is not None:
        if not models.is_dir():
            raise CheckpointError(f"{models}: no such model folder")
        for kind in ("style", "tempo"):
            p = models / f"{kind}.pt"
            why = _zip_problem(p, ())
            if why:
                raise CheckpointError(f"{p}: {why}")
            said = _checkpoint_kind(p)
            if said is not None and said != kind:
                raise CheckpointError(f"{models}: not a {kind} checkpoint ({p.name} is the {said} checkpoint)")


def _zip_problem(p: Path, members: tuple[str, ...]) -> str | None:
    if not p.is_file():
        return "no such file"
    try:
        with zipfile.ZipFile(p) as z:  # its directory only: reading every member would cost 0.15 s here
            names = z.namelist()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        return f"corrupt or unreadable file ({exc.__class__.__name__}: {exc})"
    missing = [m for m in members if m not in names]
    return f"not a ChoreoGraph file (no {', '.join(missing)})" if missing else None


def _checkpoint_kind(p: Path) -> str | None:
    """The ``kind`` a torch checkpoint's pickle names, read without unpickling it (None: not found)."""
    try:
        with zipfile.ZipFile(p) as z:
            name = next((n for n in z.namelist() if n.endswith("/data.pkl") or n == "data.pkl"), None)
            if name is None:
                return None
            data = z.read(name)
        memo: dict[int, str] = {}
        last: str | None = None  # the string just pushed (read, or fetched from the memo)
        key: str | None = None  # the string pushed before it
        for op, arg, _ in pickletools.genops(data):
            pushed: str | None = None
            if "UNICODE" in op.name or "STRING" in op.name:
                pushed = arg if isinstance(arg, str) else None
            elif op.name in ("BINPUT", "LONG_BINPUT", "PUT"):
                if last is not None:
                    memo[int(arg or 0)] = last
                continue
            elif op.name == "MEMOIZE":
                if last is not None:
                    memo[len(memo)] = last
                continue
            elif op.name in ("BINGET", "LONG_BINGET", "GET"):
                pushed = memo.get(int(arg or 0))
            if pushed is not None and last == "kind" and key != "kind":
                return pushed
            key, last = last, pushed
    except (zipfile.BadZipFile, OSError, ValueError, EOFError):
        return None
    return None
