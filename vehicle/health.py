"""Input health: when each input was last valid, judged against its declared staleness limit."""

from __future__ import annotations

import math
from collections import deque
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


@dataclass
class DeviceRate:
    """Health of one serial device (or one beam) from its rates over a sliding window, openpilot-style.

    `update(now, frames, bytes_total, errors_total)` is told each tick the arrival times of the valid frames
    that came since the previous tick and the reader's byte and checksum-error counters. The device is
    healthy when, over the last `window_s`, its valid frames come at between `min_fraction` and `max_factor`
    times `expected_hz`, its bytes within `max_bytes_per_s` (what the line can carry) and its checksum errors
    below `max_error_fraction` of its frames. A device that was unhealthy must then stay within bounds for a
    whole window before it is healthy again: staleness needs a sustained rate, one sample does not reset it.
    `refuse(now, reason)` marks it unhealthy from outside (a stuck or implausible reading).
    """

    expected_hz: float
    window_s: float
    min_fraction: float
    max_factor: float
    max_bytes_per_s: float
    max_error_fraction: float
    frames: deque = field(default_factory=deque)
    """Arrival times of the valid frames within the window."""
    counters: deque = field(default_factory=deque)
    """(time, bytes_total, errors_total) samples within the window."""
    state: str = "starting"
    """ok | starting | low_rate | high_rate | byte_rate | errors | <a reason given to refuse>"""
    within_since_s: float | None = None
    """Since when every bound has held (None: not now)."""
    first_s: float | None = None

    def update(self, now_s: float, frame_times: list[float], bytes_total: int = 0, errors_total: int = 0) -> str:
        if self.first_s is None:
            self.first_s = now_s
        self.frames.extend(frame_times)
        self.counters.append((now_s, bytes_total, errors_total))
        start = now_s - self.window_s
        while self.frames and self.frames[0] <= start:
            self.frames.popleft()
        while len(self.counters) > 1 and self.counters[1][0] <= start:
            self.counters.popleft()
        problem = self._problem(now_s)
        if problem is not None:
            self.state, self.within_since_s = problem, None
        else:
            if self.within_since_s is None:
                self.within_since_s = now_s
            if self.state != "ok" and now_s - self.within_since_s >= self.window_s:
                self.state = "ok"
        return self.state

    def _problem(self, now_s: float) -> str | None:
        span = min(self.window_s, now_s - self.first_s) if self.first_s is not None else 0.0
        if span < 0.5 * self.window_s:
            return None if self.state == "ok" else "starting"
        rate = len(self.frames) / span
        t0, b0, e0 = self.counters[0]
        _, b1, e1 = self.counters[-1]
        if now_s > t0 and (b1 - b0) / max(now_s - t0, 0.5 * self.window_s) > self.max_bytes_per_s:
            return "byte_rate"
        if rate > self.max_factor * self.expected_hz:
            return "high_rate"
        if (e1 - e0) > self.max_error_fraction * max(len(self.frames), 1):
            return "errors"
        if rate < self.min_fraction * self.expected_hz:
            return "low_rate"
        return None

    def refuse(self, now_s: float, reason: str) -> None:
        """Unhealthy from outside (e.g. its values are stuck); recovery again needs a sustained good window."""
        self.state, self.within_since_s = reason, None

    def rate_hz(self, now_s: float) -> float:
        span = min(self.window_s, now_s - self.first_s) if self.first_s is not None else 0.0
        return len(self.frames) / span if span > 0 else 0.0

    @property
    def ok(self) -> bool:
        return self.state == "ok"


def peers_gate(expected: set[int], heard: set[int], waited_s: float, wait_s: float) -> str:
    """The start-up state of the `peers` input: "ok" once every expected car has been heard, or once the car has
    waited `wait_s` (it then drives on what it has), "starting" before; "ok" at once when nothing is expected or
    `wait_s` is 0. The caller latches "ok" (a peer lost later is the peer table's business, not a restart)."""
    if not expected or wait_s <= 0 or expected <= heard or waited_s >= wait_s:
        return "ok"
    return "starting"


@dataclass
class OutputReadback:
    """Do the motor controller's outputs follow the targets the car sets? (`maestro.MaestroPort.read_positions`)

    Each tick `check` compares the positions the Maestro answered to the previous tick's request with the
    targets that tick set (`expect`). `ticks` mismatched or unanswered ticks in a row: the outputs do not follow
    (`ok` False -> `actuator_fault`). `held_forward`: the answered outputs have stood still for `ticks` ticks in
    a row with the throttle above its target, so the controller holds a forward throttle the car no longer asks
    for (a Maestro that held its outputs drove a car into a wall at 1 m/s 0.9 s after the onset, before the IMU
    showed anything) -> the e-stop relay (`safety.PowerCut`). A controller that answers nothing, garbled or late
    outputs is only `actuator_fault`: its own serial timeout sends the throttle to neutral, and the ESC brakes
    harder than an unpowered car coasts.
    """

    tolerance_quarter_us: int
    """How far an answered position may be from its target (rounding; a channel speed limit would need more)."""
    ticks: int
    """Mismatched or unanswered ticks in a row that fail the check (0: no readback)."""
    throttle_sign: int = 1
    """+1 if a longer throttle pulse is faster (the calibration's us_per_unit > 0), else -1."""
    expected: tuple[int, int] | None = None
    """[steering, throttle] targets (quarter-us) of the latest request, None if none went out."""
    bad_in_row: int = 0
    good_in_row: int = 0
    failed: bool = False
    """The check failed and has not since seen `ticks` good ticks in a row (a held output that the targets happen
    to meet again for a tick is still held: the fault does not flicker off while the car slows)."""
    held_in_row: int = 0
    mismatches: int = 0
    unanswered: int = 0
    last_answer: list[int] | None = None

    @property
    def enabled(self) -> bool:
        return self.ticks > 0

    @property
    def ok(self) -> bool:
        return not self.failed or not self.enabled

    @property
    def held_forward(self) -> bool:
        return self.enabled and self.held_in_row >= self.ticks

    def check(self, answer: list[int] | None) -> bool:
        """One tick: the answer (None: none came) to the request of the previous tick; True while it follows."""
        if not self.enabled or self.expected is None:
            return True
        before, held = self.last_answer, False
        if answer is None:
            self.unanswered += 1
            bad = True
        else:
            self.last_answer = answer
            bad = max(abs(a - e) for a, e in zip(answer, self.expected, strict=True)) > self.tolerance_quarter_us
            self.mismatches += bad
            held = (answer == before and
                    self.throttle_sign * (answer[1] - self.expected[1]) > self.tolerance_quarter_us)
        self.bad_in_row, self.good_in_row = (self.bad_in_row + 1, 0) if bad else (0, self.good_in_row + 1)
        if self.bad_in_row >= self.ticks:
            self.failed = True
        elif self.good_in_row >= self.ticks:
            self.failed = False
        self.held_in_row = self.held_in_row + 1 if held else 0
        return self.ok

    def expect(self, targets: tuple[int, int] | None) -> None:
        """The targets just requested (None: the write failed, nothing to compare at the next tick)."""
        self.expected = targets if self.enabled else None

    def view(self) -> dict:
        return {"ok": self.ok, "held_forward": self.held_forward, "mismatches": self.mismatches,
                "unanswered": self.unanswered, "last_answer": self.last_answer,
                "expected": None if self.expected is None else list(self.expected)}
