"""Input health: when each input was last valid, judged against its declared staleness limit."""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class InputHealth:
    limits_s: dict[str, float]
    """Input name -> age above which it is stale."""
    last_s: dict[str, float] = field(default_factory=dict)

    def update(self, name: str, stamp_s: float) -> None:
        """Input `name` had a valid sample at time stamp_s (monotonic)."""
        if stamp_s > self.last_s.get(name, -math.inf):
            self.last_s[name] = stamp_s

    def age(self, name: str, now_s: float) -> float:
        return now_s - self.last_s.get(name, -math.inf)

    def stale(self, name: str, now_s: float) -> bool:
        return self.age(name, now_s) > self.limits_s[name]

    def view(self, now_s: float) -> dict[str, dict[str, float | bool]]:
        return {n: {"age_s": round(self.age(n, now_s), 4) if n in self.last_s else None,
                    "stale": self.stale(n, now_s)} for n in self.limits_s}


@dataclass
class FrozenSignal:
    """Counts consecutive bit-identical readings of one sensor channel.

    A live MEMS IMU's noise (several LSB) never repeats every axis exactly `limit` times in a row, so a run
    that long means the device is stuck: its packets keep coming with valid checksums but carry no news.
    """

    limit: int
    """Consecutive identical readings that make the signal frozen (0: never)."""
    last: tuple | None = None
    repeats: int = 0

    def observe(self, reading: tuple) -> bool:
        self.repeats = self.repeats + 1 if reading == self.last else 0
        self.last = reading
        return self.frozen

    @property
    def frozen(self) -> bool:
        return self.limit > 0 and self.repeats >= self.limit
