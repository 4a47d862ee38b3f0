"""The loop's clock: a fixed-rate keeper on time.monotonic() that reports lag and missed deadlines.

The only place of the runtime that reads the clock or sleeps (serial threads stamp arrivals).
A tick that overruns its deadline by more than a period is a missed deadline; the schedule then
restarts from now instead of firing a burst of late ticks to catch up.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Tick:
    index: int
    now_s: float
    """Monotonic time the tick started."""
    wall_s: float
    """Wall-clock time (fleet-synchronised) at the same instant: belief stamps and message ages."""
    dt_s: float
    """Time since the previous tick (the period on the first)."""
    lag_s: float
    """How late this tick started relative to its deadline."""


class RateKeeper:
    def __init__(self, rate_hz: float, clock: Callable[[], float] = time.monotonic,
                 wall: Callable[[], float] = time.time, sleep: Callable[[float], None] = time.sleep) -> None:
        self.period_s = 1.0 / rate_hz
        self._clock, self._wall, self._sleep = clock, wall, sleep
        self._next_s: float | None = None
        self._last_s: float | None = None
        self.index = 0
        self.missed_deadlines = 0
        self.lag_s = 0.0
        self.max_lag_s = 0.0

    def now(self) -> float:
        return self._clock()

    def wait(self) -> Tick:
        """Sleep until the next deadline and return the tick that starts there."""
        now = self._clock()
        if self._next_s is None:
            self._next_s = now
        remaining = self._next_s - now
        if remaining > 0:
            self._sleep(remaining)
            now = self._clock()
        lag = max(0.0, now - self._next_s)
        if lag > self.period_s:
            self.missed_deadlines += 1
            self._next_s = now
        self._next_s += self.period_s
        dt = self.period_s if self._last_s is None else now - self._last_s
        self._last_s = now
        self.lag_s = lag
        self.max_lag_s = max(self.max_lag_s, lag)
        tick = Tick(self.index, now, self._wall(), dt, lag)
        self.index += 1
        return tick
