"""The worker: the one thread that owns a room's engine state (its dancer and Choreographer), and the timing of
what it runs."""

from __future__ import annotations

import asyncio
import concurrent.futures
import time
from collections import deque
from collections.abc import Callable
from typing import TypeVar

from ..timings import percentiles_ms

T = TypeVar("T")


def timed(fn: Callable[..., T], *args: object) -> tuple[T, float, float]:
    """``fn(*args)``, its wall time and the CPU time the calling thread spent on it, in seconds (the wall
    time also counts waiting for the GIL and for a core: on a busy machine the two differ)."""
    w, c = time.perf_counter(), time.thread_time()
    res = fn(*args)
    return res, time.perf_counter() - w, time.thread_time() - c


class Worker:
    """The one thread that owns a room's engine state; the event loop hands it work and awaits the result."""

    def __init__(self, keep: int = 2048) -> None:
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="choreo-engine")
        self.hop_seconds: deque[float] = deque(maxlen=keep)
        self.hops = 0

    async def run(self, fn: Callable[..., T], *args: object) -> T:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._pool, fn, *args)

    def record(self, seconds: float) -> None:
        self.hop_seconds.append(seconds)
        self.hops += 1

    def percentiles(self) -> dict[str, float | None]:
        """Hop compute p50 / p99 / max in milliseconds over the recent hops (None before any)."""
        return percentiles_ms([x * 1000.0 for x in self.hop_seconds])

    def shutdown(self, wait: bool = True) -> None:
        self._pool.shutdown(wait=wait, cancel_futures=True)
