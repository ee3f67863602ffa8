"""A publisher for a server's /ingest: the AudioSink that `choreograph send-audio` feeds (one connection per stream)."""

from __future__ import annotations

import asyncio
import logging

import numpy as np
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from engine.errors import InputError
from engine.wire import AudioBlock, AudioEnd, AudioFormat, Status, WireError, from_wire

log = logging.getLogger(__name__)


class WebSocketSink:
    """An AudioSink that publishes to ``ws://HOST:PORT/ingest``: one connection per stream.

    ``begin`` connects and sends the format header (and waits for the server's ``started``), ``feed``
    sends each block as interleaved float32 PCM, ``end`` sends ``end`` and closes. Sending waits for the
    socket (TCP back-pressure), so a publisher can never run ahead of the server by more than its buffers.
    """

    def __init__(self, url: str, open_timeout_s: float = 10.0, token: str | None = None) -> None:
        self.url = url
        self.token = token  # sent as 'Authorization: Bearer T' (never logged)
        self.open_timeout_s = open_timeout_s
        self.ws: ClientConnection | None = None
        self.fmt: AudioFormat | None = None
        self.blocks = 0
        self.samples = 0
        self.stream_ids: list[int] = []

    async def begin(self, kind: str, sample_rate: int, channels: int, name: str = "",
                    expected_s: float | None = None) -> int:
        if self.ws is not None:
            await self.end(detail="new stream")
        try:
            headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
            self.ws = await connect(self.url, compression=None, open_timeout=self.open_timeout_s, max_size=2 ** 22,
                                    additional_headers=headers)
        except InvalidStatus as exc:
            code = exc.response.status_code
            hint = " (give the server's --token)" if code == 401 else ""
            raise InputError(f"cannot publish to {self.url}: HTTP {code}{hint}") from exc
        except (OSError, TimeoutError) as exc:
            raise InputError(f"cannot publish to {self.url}: {exc}") from exc
        self.fmt = AudioFormat(sample_rate=sample_rate, channels=channels, dtype="f32le", name=name or kind,
                               duration_s=expected_s)
        await self.ws.send(self.fmt.to_wire())
        try:
            reply = from_wire(await asyncio.wait_for(self.ws.recv(), self.open_timeout_s))
        except ConnectionClosed as exc:
            raise InputError(f"{self.url} refused the stream: {exc.rcvd.reason if exc.rcvd else exc}") from exc
        except (TimeoutError, WireError) as exc:
            raise InputError(f"{self.url} did not accept the stream: {exc}") from exc
        if not isinstance(reply, Status):
            raise InputError(f"{self.url} answered with a {reply.TYPE} message, expected a status")
        self.stream_ids.append(reply.stream)
        return reply.stream

    async def feed(self, block: np.ndarray) -> None:
        if self.ws is None:
            raise InputError("audio before the stream began")
        data = np.ascontiguousarray(block, dtype="<f4")
        try:
            await self.ws.send(AudioBlock(data.tobytes(), seq=self.blocks).to_wire())
        except ConnectionClosed as exc:
            raise InputError(f"{self.url} closed the connection: {exc}") from exc
        self.blocks += 1
        self.samples += data.shape[0]

    async def end(self, lost: bool = False, detail: str = "") -> None:
        ws, self.ws = self.ws, None
        if ws is None:
            return
        try:
            if not lost:
                await ws.send(AudioEnd(detail).to_wire())
            await ws.close()
        except ConnectionClosed:
            pass
