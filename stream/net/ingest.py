"""The ingest gate: one network publisher at a time on /ingest feeds a room's AudioSink."""

from __future__ import annotations

import asyncio
import logging

from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode

from engine.choreography.hops import check_format
from engine.errors import InputError
from engine.wire import AudioBlock, AudioEnd, AudioFormat, Status, WireError, from_wire

from ..live.sources import AudioSink

log = logging.getLogger(__name__)


class IngestGate:
    """Accepts one publisher at a time on /ingest: a format header, then PCM blocks, then ``end``.

    A second publisher is closed with 1013 (try again later); a malformed message closes with 1002 and
    ends the stream as lost, as does a disconnect without ``end``.
    """

    kind = "ingest"

    def __init__(self, sink: AudioSink, format_timeout_s: float = 10.0) -> None:
        self.sink = sink
        self.format_timeout_s = format_timeout_s
        self.publisher: ServerConnection | None = None
        self.overflows = 0
        self.publishers_total = 0

    async def handle(self, ws: ServerConnection) -> None:
        if self.publisher is not None:
            await ws.close(CloseCode.TRY_AGAIN_LATER, "another publisher is connected")
            return
        self.publisher = ws
        self.publishers_total += 1
        try:
            await self._publish(ws)
        finally:
            self.publisher = None

    async def _publish(self, ws: ServerConnection) -> None:
        try:
            first = await asyncio.wait_for(ws.recv(), self.format_timeout_s)
            fmt = from_wire(first)
            if not isinstance(fmt, AudioFormat):
                raise WireError(f"the first message must be a format header, got {fmt.TYPE}")
        except (TimeoutError, WireError, ConnectionClosed) as exc:
            log.warning("publisher %s rejected: %s", ws.remote_address, exc or "no format header in time")
            await ws.close(CloseCode.PROTOCOL_ERROR, str(exc)[:120] or "no format header")
            return
        try:
            check_format(fmt.sample_rate, fmt.channels, f"publisher {fmt.name or ws.remote_address}")
        except InputError as exc:
            log.warning("publisher %s rejected: %s", ws.remote_address, exc)
            await ws.close(CloseCode.PROTOCOL_ERROR, str(exc)[:120])
            return
        sid = await self.sink.begin(self.kind, fmt.sample_rate, fmt.channels, fmt.name, fmt.duration_s)
        lost, detail = True, "publisher disconnected"
        try:  # from here on the stream ends whatever happens, even if the publisher is gone before 'started'
            await ws.send(Status(state="started", stream=sid, detail="publishing").to_wire())
            async for data in ws:
                msg = from_wire(data)
                if isinstance(msg, AudioBlock):
                    await self.sink.feed(fmt.decode(msg.data))
                elif isinstance(msg, AudioEnd):
                    lost, detail = False, msg.detail or "publisher ended"
                    break
                else:
                    raise WireError(f"unexpected {msg.TYPE} message from a publisher")
        except WireError as exc:
            detail = f"bad message: {exc}"
            await ws.close(CloseCode.PROTOCOL_ERROR, str(exc)[:120])
        except ConnectionClosed:
            pass
        finally:
            await asyncio.shield(self.sink.end(lost=lost, detail=detail))
        if not lost:
            await ws.close(CloseCode.NORMAL_CLOSURE, "stream ended")
