"""Clocks: the wall clock (scalable, so replays and tests can run faster than real time) and the music clock."""

from __future__ import annotations

import asyncio
import time
from collections import deque


class Clock:
    """Monotonic seconds at ``rate`` times real time (rate 1: the wall clock; rate 20: 20x faster)."""

    def __init__(self, rate: float = 1.0) -> None:
        if not rate > 0:
            raise ValueError(f"clock rate must be positive, got {rate}")
        self.rate = float(rate)
        self._origin = time.monotonic()

    def now(self) -> float:
        """Clock seconds since the clock was made."""
        return (time.monotonic() - self._origin) * self.rate

    def at(self, monotonic_s: float) -> float:
        """The clock's reading at ``time.monotonic()`` = ``monotonic_s`` (past or future)."""
        return (monotonic_s - self._origin) * self.rate

    def to_real(self, clock_seconds: float) -> float:
        """A clock duration in real seconds (for event-loop timeouts)."""
        return max(0.0, clock_seconds / self.rate)

    def epoch(self, clock_time: float) -> float:
        """The Unix time at which this clock reads (or read) ``clock_time``."""
        return time.time() + (clock_time - self.now()) / self.rate

    async def sleep_until(self, clock_time: float) -> None:
        """Wait until the clock reads ``clock_time`` (a deadline, not a fixed pause)."""
        dt = clock_time - self.now()
        if dt > 0:
            await asyncio.sleep(self.to_real(dt))


class MusicClock:
    """Where the music is now, in music seconds, from when its samples arrived (sample counts, not wall time).

    Each arrival anchors the clock at (music position of the newest sample, clock time). Between arrivals
    the position runs on with the clock, but at most ``ahead_s`` past the newest sample while the source
    is live, so frames stop when the audio stops; after ``end`` it runs on freely (the last frames play
    out). Before the first samples arrive it stays at 0: music time 0 is when the music comes, not when its
    stream began (a viewer who joins in between misses nothing). The position never goes backwards.
    ``position(now)`` also answers for a moment already past, from the last ``HISTORY`` anchorings (a pacer that
    wakes late asks where the music was when its first viewer came).
    """

    HISTORY = 64

    def __init__(self, clock: Clock, ahead_s: float = 1.25) -> None:
        self.clock = clock
        self.ahead_s = ahead_s
        now = clock.now()
        self._anchor_pos = 0.0
        self._anchor_at = now
        self._floor = 0.0
        self._live = True
        self._heard = False  # any samples yet
        self._changed = asyncio.Event()
        # (clock time it took effect, anchor position, anchor time, floor, live, heard): the states, oldest first
        self._states: deque[tuple[float, float, float, float, bool, bool]] = deque(maxlen=self.HISTORY)
        self._record(now)
        self.epoch_t0 = clock.epoch(now)
        """Unix time at which music time 0 played (estimated when the stream began: its first samples follow at
        once from a file or a device, within a network hop from a publisher; the hello keeps this one value)."""

    @property
    def received_s(self) -> float:
        """Music time of the newest sample that arrived."""
        return self._anchor_pos

    def advance(self, music_pos: float) -> None:
        """Samples up to ``music_pos`` seconds have arrived now."""
        self._floor = self.position()
        self._anchor_pos = max(self._anchor_pos, music_pos)
        self._anchor_at = self.clock.now()
        self._heard = True
        self._record(self._anchor_at)
        self._notify()

    def end(self) -> None:
        """The source ended: from now on the position runs freely with the clock."""
        self._floor = self.position()
        self._live = False
        self._record(self.clock.now())
        self._notify()

    def _state_at(self, now: float) -> tuple[float, float, float, float, bool, bool]:
        """The state in effect at clock time ``now``: the newest one (the usual case), else the last kept before it,
        else the oldest kept."""
        states = self._states
        if now >= states[-1][0]:
            return states[-1]
        return next((st for st in reversed(states) if st[0] <= now), states[0])

    def _record(self, at: float) -> None:
        self._states.append((at, self._anchor_pos, self._anchor_at, self._floor, self._live, self._heard))

    def position(self, now: float | None = None) -> float:
        """Music seconds at clock time ``now`` (default: now); a time before the oldest state kept reads that state."""
        now = self.clock.now() if now is None else now
        _, anchor_pos, anchor_at, floor, live, heard = self._state_at(now)
        if live and not heard:
            return floor
        p = anchor_pos + max(0.0, now - anchor_at)
        if live:
            p = min(p, anchor_pos + self.ahead_s)
        return max(p, floor)

    async def wait_until(self, music_pos: float) -> None:
        """Wait until the music reaches ``music_pos`` seconds (wakes on arrivals, else at the deadline)."""
        while True:
            now = self.clock.now()
            if self.position(now) >= music_pos:
                return
            timeout: float | None = None
            if not self._live or (self._heard and music_pos <= self._anchor_pos + self.ahead_s):
                timeout = self.clock.to_real(self._anchor_at + (music_pos - self._anchor_pos) - now)
            ev = self._changed
            try:
                await asyncio.wait_for(ev.wait(), timeout)
            except TimeoutError:
                pass

    def _notify(self) -> None:
        self._changed.set()
        self._changed = asyncio.Event()
