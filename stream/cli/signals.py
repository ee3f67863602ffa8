"""SIGINT/SIGTERM for the long-running commands (serve, relay): the first stops cleanly, a second exits."""

from __future__ import annotations

import asyncio
import os
import signal
import sys


def install_signals(stop: asyncio.Event, command: str, closing: str) -> list[signal.Signals]:
    """SIGINT/SIGTERM set ``stop`` (saying ``choreograph COMMAND: SIG: CLOSING``); a second one exits at once
    with 130. Returns the signals to hand to ``remove_signals``."""
    loop = asyncio.get_running_loop()
    count = {"n": 0}

    def on_signal(signame: str) -> None:
        count["n"] += 1
        if count["n"] == 1:
            print(f"choreograph {command}: {signame}: {closing} (again to force)", file=sys.stderr, flush=True)
            stop.set()
        else:
            print(f"choreograph {command}: {signame} again: exiting now", file=sys.stderr, flush=True)
            os._exit(130)

    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, on_signal, sig.name)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):  # not the main thread, or no such support
            pass
    return installed


def remove_signals(sigs: list[signal.Signals]) -> None:
    loop = asyncio.get_running_loop()
    for sig in sigs:
        loop.remove_signal_handler(sig)
