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


class StepPrinter:
    """Says on stderr what a start-up is doing: a line per phase (``say(phase, detail, fraction)``), with a
    bar for the phase's progress on a terminal and a line per quarter elsewhere; ``also`` gets every report
    too (e.g. the listener that answers /healthz while the server starts)."""

    def __init__(self, prefix: str, stream: TextIO | None = None,
                 also: Callable[[str, str, float | None], None] | None = None) -> None:
        self.prefix = prefix
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.also = also
        self.t0 = time.monotonic()
        self.phase = ""
        self._quarter = -1
        self._bar = False

    def __call__(self, phase: str, detail: str = "", fraction: float | None = None) -> None:
        if self.also is not None:
            self.also(phase, detail, fraction)
        at = f"{time.monotonic() - self.t0:5.1f} s"
        if phase != self.phase:
            self._end_bar()
            self.phase, self._quarter = phase, -1
            self._write(f"{self.prefix}: [{at}] {phase}{': ' + detail if detail and fraction is None else ''}\n")
        if fraction is None:
            return
        if self.tty:
            bar = "#" * int(min(1.0, fraction) * 30)
            self.stream.write(f"\r  [{bar:<30}] {fraction * 100:3.0f}% {detail[:40]:<40}")
            self.stream.flush()
            self._bar = True
        elif int(fraction * 4) > self._quarter:
            self._quarter = int(fraction * 4)
            self._write(f"{self.prefix}: [{at}]   {fraction * 100:3.0f}% {detail}\n")

    def done(self, what: str) -> None:
        self._end_bar()
        self._write(f"{self.prefix}: [{time.monotonic() - self.t0:5.1f} s] {what}\n")
        self.phase = ""

    def _end_bar(self) -> None:
        if self._bar:
            self.stream.write("\n")
            self._bar = False

    def _write(self, text: str) -> None:
        self.stream.write(text)
        self.stream.flush()
