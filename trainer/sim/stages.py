"""Per-stage wall time of `FleetEnv.step`, for profiling (`bench/sim_throughput.py --stages`).

Off by default: `FleetEnv.stage_times` is None and every stage runs under a no-op context. Set it to a
`StageTimes` and each stage's seconds add up in it. The clock is injected (tests pass a fake one).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext


class StageTimes:
    """Seconds and calls per stage name."""

    def __init__(self, clock: Callable[[], float] = time.perf_counter) -> None:
        self.clock = clock
        self.seconds: Counter[str] = Counter()
        self.calls: Counter[str] = Counter()

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = self.clock()
        try:
            yield
        finally:
            self.seconds[name] += self.clock() - t0
            self.calls[name] += 1

    def per_step_ms(self, steps: int) -> dict[str, float]:
        """Milliseconds per step of each stage, largest first."""
        return {k: 1e3 * v / steps for k, v in self.seconds.most_common()}


def untimed(name: str) -> AbstractContextManager[None]:
    """The stage context when nothing is timed."""
    return nullcontext()
