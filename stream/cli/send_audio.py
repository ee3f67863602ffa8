"""`choreograph send-audio`: publish a file (at real-time pace) or a microphone to a server's /ingest."""

from __future__ import annotations

import argparse
import asyncio
import os
import time
from typing import Any

from engine.errors import ConfigError

from ..live.clock import Clock
from ..net.security import TOKEN_ENV
from .devices import device_arg
from .signals import install_signals, remove_signals


def add_parser(sub: Any) -> None:
    a = sub.add_parser("send-audio", help="publish audio to a server started with --ingest",
                       description="Send a file (at real-time pace) or a microphone to ws://HOST:PORT/ingest.")
    what = a.add_mutually_exclusive_group(required=True)
    what.add_argument("file", nargs="?", metavar="FILE", help="audio file to send")
    what.add_argument("--mic", action="store_true", help="send an input device instead (see --device)")
    a.add_argument("url", metavar="URL", help="the server's ingest address, e.g. ws://127.0.0.1:8765/ingest")
    a.add_argument("--device", metavar="DEVICE", help="with --mic: input device index or name (default: system's)")
    a.add_argument("--speed", type=float, default=1.0, metavar="X", help="file pace (default 1: real time)")
    a.add_argument("--token", metavar="T", default=os.environ.get(TOKEN_ENV),
                   help=f"the server's publisher token, sent as 'Authorization: Bearer T' (default: ${TOKEN_ENV})")
    a.set_defaults(func=run_send_audio)


def run_send_audio(args: argparse.Namespace) -> int:
    if args.speed <= 0:
        raise ConfigError("--speed must be positive")
    return asyncio.run(_send(args))


async def _send(args: argparse.Namespace) -> int:
    from ..live.sources import MicSource, ReplaySource
    from ..net.publisher import WebSocketSink

    sink = WebSocketSink(args.url, token=args.token)
    source: Any = (ReplaySource(args.file, Clock(args.speed)) if args.file
                   else MicSource(device_arg(args.device) if args.device else None))
    stop = asyncio.Event()
    sigs = install_signals(stop, "send-audio", "ending the stream")
    task = asyncio.create_task(source.run(sink))
    stopper = asyncio.create_task(stop.wait())
    t0 = time.monotonic()
    try:
        await asyncio.wait([task, stopper], return_when=asyncio.FIRST_COMPLETED)
    finally:
        stopper.cancel()
        if not task.done():
            task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await sink.end()
        remove_signals(sigs)
    if task.done() and not task.cancelled() and task.exception() is not None:
        raise task.exception()  # type: ignore[misc]
    rate = sink.fmt.sample_rate if sink.fmt else 1
    print(f"sent {sink.samples / rate:.1f} s of audio in {time.monotonic() - t0:.1f} s to {args.url}")
    return 0
