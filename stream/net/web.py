"""HTTP for the browser: the built viewer's static files at GET /, the avatars at GET /avatar/ (no path traversal)
and the replayed audio."""

from __future__ import annotations

import logging
import re
from http import HTTPStatus
from pathlib import Path, PurePosixPath
from urllib.parse import unquote

from websockets.datastructures import Headers
from websockets.http11 import Response

log = logging.getLogger(__name__)


AUDIO_PATH = "/audio"

AVATAR_PATH = "/avatar/"
"""Where the viewer finds the avatars (``/avatar/mannequin.vrm``: the generated VRM 1.0 mannequin)."""
AVATAR_DIR = Path(__file__).resolve().parents[1] / "assets" / "avatar"

CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".mjs": "text/javascript",
    ".css": "text/css; charset=utf-8", ".json": "application/json", ".svg": "image/svg+xml", ".png": "image/png",
    ".ico": "image/x-icon", ".wasm": "application/wasm", ".txt": "text/plain; charset=utf-8",
    ".vrm": "model/gltf-binary", ".vrma": "model/gltf-binary", ".glb": "model/gltf-binary",
    ".ogg": "audio/ogg", ".oga": "audio/ogg", ".wav": "audio/wav", ".flac": "audio/flac", ".mp3": "audio/mpeg",
}

NOT_BUILT = """<!doctype html><meta charset="utf-8"><title>ChoreoGraph Live</title>
<h1>ChoreoGraph Live</h1>
<p>The browser viewer is not built in this installation. Build it with
<code>cd web &amp;&amp; npm ci &amp;&amp; npm run build</code>
(it writes <code>stream/web/dist</code>), then reload.</p>
<p>The server runs without it: poses at <code>/poses?fps=20|30|60</code>, health at <a href="/healthz">/healthz</a>,
metrics at <a href="/metrics">/metrics</a>.</p>
"""

_RANGE = re.compile(r"^bytes=(\d*)-(\d*)$")


def response(status: HTTPStatus, body: bytes, content_type: str, extra: list[tuple[str, str]] | None = None,
             cache: str = "no-store") -> Response:
    headers = Headers([("Content-Type", content_type), ("Content-Length", str(len(body))),
                       ("Cache-Control", cache), ("X-Content-Type-Options", "nosniff"), ("Connection", "close")]
                      + (extra or []))
    return Response(status.value, status.phrase, headers, body)


def text_response(status: HTTPStatus, body: str, content_type: str = "text/plain; charset=utf-8",
                  extra: list[tuple[str, str]] | None = None) -> Response:
    """A short answer (an error's reason, JSON, metrics text), never cached."""
    return response(status, body.encode(), content_type, extra)


def safe_relative(url_path: str) -> PurePosixPath | None:
    """The URL path as a relative path inside the web root, or None for anything that could leave it
    (``..``, backslashes, NUL, hidden names, absolute or drive paths after decoding)."""
    rel = unquote(url_path).lstrip("/")
    if not rel:
        return PurePosixPath("index.html")
    if "\\" in rel or "\0" in rel or ":" in rel:
        return None
    parts = PurePosixPath(rel).parts
    if any(p in ("", ".", "..") or p.startswith(".") for p in parts):
        return None
    return PurePosixPath(*parts)


class StaticFiles:
    """Files under ``root`` and, at AVATAR_PATH, under ``avatars`` (read once, then kept: the viewer and the
    mannequin are a few hundred kB)."""

    def __init__(self, root: Path | None, avatars: Path | None = AVATAR_DIR) -> None:
        self.root = root.resolve() if root is not None else None
        self.avatars = avatars.resolve() if avatars is not None else None
        self._cache: dict[str, bytes] = {}

    @property
    def built(self) -> bool:
        return self.root is not None and (self.root / "index.html").is_file()

    def response(self, url_path: str) -> Response | None:
        """The file for a GET of ``url_path``; the 'not built' page at / without a build; None: not a file here."""
        if url_path.startswith(AVATAR_PATH):
            return self._file(self.avatars, url_path[len(AVATAR_PATH) - 1:], "avatar/")
        if not self.built:
            if url_path in ("/", "/index.html"):
                return response(HTTPStatus.OK, NOT_BUILT.encode(), CONTENT_TYPES[".html"])
            return None
        return self._file(self.root, url_path, "")

    def _file(self, root: Path | None, url_path: str, prefix: str) -> Response | None:
        rel = safe_relative(url_path) if root is not None else None
        if root is None or rel is None:
            return None
        target = (root / rel).resolve()
        if not target.is_relative_to(root) or not target.is_file():
            return None
        key = prefix + rel.as_posix()
        data = self._cache.get(key)
        if data is None:
            data = target.read_bytes()
            self._cache[key] = data
        ctype = CONTENT_TYPES.get(target.suffix.lower(), "application/octet-stream")
        cache = "no-cache" if key == "index.html" else "public, max-age=3600"
        return response(HTTPStatus.OK, data, ctype, cache=cache)


AUDIO_CHUNK = 4 << 20
"""The most an open-ended byte range (``bytes=N-``, what a media element asks for) is answered with; the page asks
for the rest as it plays (RFC 9110 lets a 206 hold less than an open range asked for)."""


def audio_response(path: Path, range_header: str | None) -> Response:
    """The replayed file, whole or the byte range asked for (206), so the page can seek in it. Reads only the
    bytes it sends (blocking: the server runs it in a worker thread)."""
    ctype = CONTENT_TYPES.get(path.suffix.lower(), "application/octet-stream")
    accept = [("Accept-Ranges", "bytes")]

    def unsatisfiable(size: int) -> Response:
        return response(HTTPStatus.REQUESTED_RANGE_NOT_SATISFIABLE, b"", ctype,
                        accept + [("Content-Range", f"bytes */{size}")])

    try:
        n = path.stat().st_size
        m = _RANGE.match(range_header.strip()) if range_header else None
        if m is None or not (m.group(1) or m.group(2)):
            start, end, partial = 0, n - 1, False
        elif m.group(1):
            start = int(m.group(1))
            end = min(int(m.group(2)), n - 1) if m.group(2) else min(n - 1, start + AUDIO_CHUNK - 1)
            partial = True
        else:  # the last N bytes
            start, end, partial = max(0, n - int(m.group(2))), n - 1, True
        if partial and (start >= n or start > end):
            return unsatisfiable(n)
        with path.open("rb") as f:
            f.seek(start)
            data = f.read(max(0, end + 1 - start))
    except OSError as exc:
        log.warning("cannot serve %s: %s", path, exc)
        return response(HTTPStatus.NOT_FOUND, b"audio file unreadable\n", "text/plain; charset=utf-8")
    if not partial:
        return response(HTTPStatus.OK, data, ctype, accept, cache="no-cache")
    if not data:  # the file shrank since its stat
        return unsatisfiable(0)
    end = start + len(data) - 1
    return response(HTTPStatus.PARTIAL_CONTENT, data, ctype,
                    accept + [("Content-Range", f"bytes {start}-{end}/{n}")], cache="no-cache")
