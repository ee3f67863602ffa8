"""A dependency-free progress bar on stderr (quiet when stderr is not a terminal unless forced)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO


class Progress:
    """``Progress(total, "building")``; call ``update(i, label)``; ``close()`` at the end."""

    def __init__(self, total: int, what: str, stream: TextIO | None = None, enabled: bool | None = None) -> None:
        self.total = max(1, total)
        self.what = what
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.t0 = time.monotonic()
        self._last = -1.0

    def update(self, done: int, label: str = "") -> None:
        now = time.monotonic()
        if not self.enabled or (now - self._last < 0.1 and done < self.total):
            return
        self._last = now
        frac = min(1.0, done / self.total)
        bar = "#" * int(frac * 30)
        eta = (now - self.t0) / frac * (1 - frac) if frac > 0 else 0.0
        self.stream.write(f"\r{self.what} [{bar:<30}] {done}/{self.total} {label[:30]:<30} eta {eta:5.0f}s")
        self.stream.flush()

    def step_callback(self) -> Callable[[int, int], None]:
        """A ``progress(done, total)`` callback for library code that reports steps."""
        return lambda done, total: self.update(done)

    def close(self) -> None:
        if self.enabled:
            self.stream.write(f"\r{self.what}: done in {time.monotonic() - self.t0:.1f}s" + " " * 60 + "\n")
            self.stream.flush()
