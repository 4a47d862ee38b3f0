"""The safety guard: the last word before every motor command.

In order (the first that applies names the guard state):
1. non-finite command -> controlled stop (`nonfinite`), counted;
2. estimator invalid (`SafetySection.max_position_std_m`) or inputs stale (`imu_stale_s`,
   `ranges_stale_s`) -> controlled stop: the speed set-point ramps down at `stop_decel_mps2`, the
   steering holds its last value (a car on a loop that straightened its wheels would leave the lane);
3. time to collision below `ttc_brake_s`, or a gap below `min_gap_m`, to what is ahead (the believed
   car ahead fused with the front range, or an obstacle only the front range sees, closing at the
   range rate: `features.find_ahead`) -> brake: set-point 0 at once (an emergency bypasses the speed
   rate limit), whatever the state;
4. always: speed in [0, max_speed], wheel angle within the servo end stop, steering rate limit
   `steer_rate_radps`, speed rise limit `speed_rate_mps2`.
On exit the runtime sends neutral (`neutral_command`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from marlcc.shared.model import VehicleParams
from marlcc.vehicle.config import SafetySection

OK = "ok"
STATES = ("ok", "nonfinite", "estimator_invalid", "imu_stale", "ranges_stale", "ttc_brake", "min_gap")


@dataclass(frozen=True)
class GuardInputs:
    speed_mps: float
    """Believed own speed."""
    estimator_valid: bool
    imu_age_s: float
    """Time since the last valid IMU sample (inf if never)."""
    ranges_age_s: float
    """Time since the last valid range of any ultrasonic sensor (inf if never)."""
    ahead_gap_m: float | None = None
    """Gap to whatever is ahead (`features.find_ahead`: the believed car, fused with the front range, or what
    the front range alone sees closer than the walls explain), None if nothing."""
    ahead_closing_mps: float = 0.0


@dataclass(frozen=True)
class GuardedCommand:
    speed_mps: float
    steering_rad: float
    state: str


def time_to_collision(gap_m: float, closing_mps: float) -> float:
    return gap_m / closing_mps if closing_mps > 1e-6 else math.inf


@dataclass
class SafetyGuard:
    limits: SafetySection
    params: VehicleParams
    last_speed_mps: float = 0.0
    last_steering_rad: float = 0.0
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STATES, 0))

    def reason_to_stop(self, g: GuardInputs) -> str | None:
        lim = self.limits
        if not g.estimator_valid:
            return "estimator_invalid"
        if g.imu_age_s > lim.imu_stale_s:
            return "imu_stale"
        if g.ranges_age_s > lim.ranges_stale_s:
            return "ranges_stale"
        return None

    def apply(self, speed_mps: float, steering_rad: float, g: GuardInputs, dt: float) -> GuardedCommand:
        """The command to send this tick, for the controller's (speed set-point, wheel angle)."""
        lim, p = self.limits, self.params
        max_speed = min(lim.max_speed_mps, p.max_speed_mps)
        state = OK
        if not (math.isfinite(speed_mps) and math.isfinite(steering_rad)):
            state, speed_mps, steering_rad = "nonfinite", self.last_speed_mps, self.last_steering_rad
            stop = True
        else:
            reason = self.reason_to_stop(g)
            stop = reason is not None
            if stop:
                state = reason
                steering_rad = self.last_steering_rad
        if stop:
            speed_mps = max(0.0, self.last_speed_mps - lim.stop_decel_mps2 * dt)
        speed_mps = min(max(speed_mps, 0.0), max_speed, self.last_speed_mps + lim.speed_rate_mps2 * dt)
        gap = math.inf if g.ahead_gap_m is None else g.ahead_gap_m
        closing = g.ahead_closing_mps
        collision = None
        if gap < lim.min_gap_m:
            collision = "min_gap"
        elif time_to_collision(gap, closing) < lim.ttc_brake_s:
            collision = "ttc_brake"
        if collision is not None:
            speed_mps = 0.0
            state = collision if state == OK else state
        step = lim.steer_rate_radps * dt
        steering_rad = min(max(steering_rad, self.last_steering_rad - step), self.last_steering_rad + step)
        steering_rad = min(max(steering_rad, -p.max_steer_rad), p.max_steer_rad)
        self.last_speed_mps, self.last_steering_rad = speed_mps, steering_rad
        self.counts[state] += 1
        return GuardedCommand(speed_mps, steering_rad, state)


def neutral_command() -> GuardedCommand:
    return GuardedCommand(0.0, 0.0, "neutral")
