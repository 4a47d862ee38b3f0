"""The safety guard: the last word before every motor command.

In order (the first that applies names the guard state):
1. non-finite command -> controlled stop (`nonfinite`), counted;
2. a reason to stop -> controlled stop: the speed set-point ramps down at `stop_decel_mps2`, the steering
   holds its last value (a car on a loop that straightened its wheels would leave the lane), except in
   `actuator_fault`, `imu_stale` and `imu_fault` (STEER_WHILE_STOPPING), where the belief is sound and the
   car keeps its lane while it stops. Reasons, in order: a device has not yet shown its rate for a whole
   window after start-up (`starting`); the last motor write failed or was late (`actuator_fault`); the
   estimator is invalid (`max_position_std_m`) or inconsistent with the IMU (`estimator_inconsistent`: IMU
   updates rejected tick after tick; `inconsistent_latched` once that stop began `inconsistent_latch_events`
   times within `inconsistent_latch_window_s`: the car then stays stopped until the runtime restarts), and after that
   until its ranges place it again, re-localised or verified in place (`pose_suspect`: the belief may have
   run on while the car stood; driving on it took a car 0.9 m off its place for 13 s, and one into a wall);
   the IMU is stale or unhealthy (`imu_stale`, `imu_fault`: wrong rate, frozen, garbage); no healthy side
   or angled beam to keep the lane with (`ranges_stale`, `ranges_fault`); the front beam unhealthy for
   longer than `front_degraded_s` (`front_fault`); before that the car crawls at `front_degraded_speed_mps`
   (`front_degraded`);
3. collision braking, whatever the state, set-point 0 at once (an emergency bypasses the speed rate limit):
   first on the raw front range (`range_min_gap`, `range_ttc`): an obstacle is a forward range shorter
   than the nearest wall the track map predicts at the car's pose (`vehicle.brain`), closing at the
   range's own rate; a range below `min_gap_m` brakes even where the map predicts a wall. This is the
   last line of defence and uses no belief of any other car. Then on the believed car ahead, fused with
   the front range (`min_gap`, `ttc_brake`). Beliefs may add caution, never remove it: the nearer of
   the two gaps also caps the speed set-point at what stops within it at `stop_decel_mps2`;
4. always: speed in [0, max_speed], wheel angle within the servo end stop, steering rate limit
   `steer_rate_radps`, speed rise limit `speed_rate_mps2`.
On exit the runtime sends neutral (`neutral_command`).

Behind the guard, `PowerCut` decides the e-stop relay on the ESC's power (`devices.relay`): the second path
to the wheels for a motor controller that no longer obeys (a Maestro that holds its outputs drove a car into
the wall at 1 m/s with the guard commanding a stop).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from marlcc.shared.model import VehicleParams
from marlcc.vehicle.config import SafetySection

OK = "ok"
STOP_REASONS = ("starting", "actuator_fault", "estimator_invalid", "inconsistent_latched", "estimator_inconsistent",
                "pose_suspect", "imu_stale", "imu_fault", "ranges_stale", "ranges_fault", "front_fault")
CREEP_MPS = 0.05
"""A stopping speed below this is 0 (no creeping up to the car ahead)."""
STEER_WHILE_STOPPING = ("actuator_fault", "imu_stale", "imu_fault")
"""Stops during which the car keeps steering on its belief: the belief is sound, it is the motor controller that
may not obey (held wheels at a bend's entry took a stopping car into the wall, motor:garbage), or the IMU that
went missing or bad (the ranges and the command carry the belief through the stop: an IMU that froze at a loop's
entry, imu:stuck, sent a car stopping with held wheels into the wall at 0.24 m/s). Every other stop holds the
steering, the belief being in doubt."""
BRAKES = ("range_min_gap", "range_ttc", "min_gap", "ttc_brake")
STATES = ("ok", "nonfinite", *STOP_REASONS, "front_degraded", *BRAKES)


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
    range_obstacle_m: float | None = None
    """Gap to an obstacle the raw front range sees nearer than the map's walls (None: none), independent of beliefs."""
    range_closing_mps: float = 0.0
    """Rate at which that range shrinks."""
    front_range_m: float | None = None
    """The raw front range (None: no fresh reading); below min_gap_m it brakes whatever the map says."""
    corner_range_m: float | None = None
    """The nearest raw angled front range (front_left, front_right; None: none fresh); below corner_min_range_m it
    brakes whatever the map says."""
    front_ok: bool = True
    """The front beam is healthy (rate, plausibility)."""
    front_bad_s: float = 0.0
    """How long it has been unhealthy."""
    imu_ok: bool = True
    """The IMU is healthy (rate, errors, not frozen)."""
    lateral_ok: bool = True
    """At least one side or angled beam is healthy."""
    actuator_ok: bool = True
    """The last motor write went out in time."""
    estimator_consistent: bool = True
    """The IMU agrees with the belief (not rejected tick after tick)."""
    inconsistent_latched: bool = False
    """The estimator was inconsistent too often (`SafetySection.inconsistent_latch_events`): stopped for good."""
    pose_verified: bool = True
    """The belief's along-track position is not suspect: no inconsistency since the ranges last placed the car
    (re-localised, or verified in place)."""
    starting: bool = False
    """A device has not yet shown a whole window at its rate since start-up."""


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
        checks = (
            (g.starting, "starting"),
            (not g.actuator_ok, "actuator_fault"),
            (not g.estimator_valid, "estimator_invalid"),
            (g.inconsistent_latched, "inconsistent_latched"),
            (not g.estimator_consistent, "estimator_inconsistent"),
            (not g.pose_verified, "pose_suspect"),
            (g.imu_age_s > lim.imu_stale_s, "imu_stale"),
            (not g.imu_ok, "imu_fault"),
            (g.ranges_age_s > lim.ranges_stale_s, "ranges_stale"),
            (not g.lateral_ok, "ranges_fault"),
            (not g.front_ok and g.front_bad_s >= lim.front_degraded_s, "front_fault"),
        )
        return next((reason for bad, reason in checks if bad), None)

    def collision_brake(self, g: GuardInputs) -> str | None:
        """Which collision brake applies, the belief-free range brake first (None: none)."""
        lim = self.limits
        if g.front_range_m is not None and g.front_range_m < lim.min_gap_m:
            return "range_min_gap"
        if g.corner_range_m is not None and g.corner_range_m < lim.corner_min_range_m:
            return "range_min_gap"
        if g.range_obstacle_m is not None:
            if g.range_obstacle_m < lim.min_gap_m:
                return "range_min_gap"
            if time_to_collision(g.range_obstacle_m, g.range_closing_mps) < lim.ttc_brake_s:
                return "range_ttc"
        if g.ahead_gap_m is not None:
            if g.ahead_gap_m < lim.min_gap_m:
                return "min_gap"
            if time_to_collision(g.ahead_gap_m, g.ahead_closing_mps) < lim.ttc_brake_s:
                return "ttc_brake"
        return None

    def stopping_speed(self, g: GuardInputs) -> float:
        """The fastest speed that, after `stop_reaction_s` and braking at stop_decel_mps2, stops
        `standstill_margin_m` short of min_gap_m before the nearer of the two gaps (below CREEP_MPS: 0), so a
        car does not inch up to what is ahead until the brake fires (a beam does not see a corner)."""
        gaps = [x for x in (g.range_obstacle_m, g.ahead_gap_m) if x is not None]
        if not gaps:
            return math.inf
        lim = self.limits
        room = max(min(gaps) - lim.min_gap_m - lim.standstill_margin_m, 0.0)
        a, t = lim.stop_decel_mps2, lim.stop_reaction_s
        v = a * (math.sqrt(t * t + 2.0 * room / a) - t)
        return v if v >= CREEP_MPS else 0.0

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
                if reason not in STEER_WHILE_STOPPING:
                    steering_rad = self.last_steering_rad
        if stop:
            speed_mps = max(0.0, self.last_speed_mps - lim.stop_decel_mps2 * dt)
        elif not g.front_ok:  # degraded: slow down to a crawl (at the stop's deceleration), then crawl
            state = "front_degraded"
            crawl = max(lim.front_degraded_speed_mps, self.last_speed_mps - lim.stop_decel_mps2 * dt)
            speed_mps = min(speed_mps, crawl)
        speed_mps = min(max(speed_mps, 0.0), max_speed, self.last_speed_mps + lim.speed_rate_mps2 * dt,
                        self.stopping_speed(g))
        brake = self.collision_brake(g)
        if brake is not None:
            speed_mps = 0.0
            state = brake if state in (OK, "front_degraded") else state
        step = lim.steer_rate_radps * dt
        steering_rad = min(max(steering_rad, self.last_steering_rad - step), self.last_steering_rad + step)
        steering_rad = min(max(steering_rad, -p.max_steer_rad), p.max_steer_rad)
        self.last_speed_mps, self.last_steering_rad = speed_mps, steering_rad
        self.counts[state] += 1
        return GuardedCommand(speed_mps, steering_rad, state)


POWER_CUT_STOPS = ("inconsistent_latched", "estimator_inconsistent")
"""Stops that say the car does not move as it is told. Not `actuator_fault` alone: a Maestro that fails its
writes or garbles them sends the throttle to neutral by its own serial timeout, and a braking ESC stops the car
sooner than an unpowered one coasts (cutting on it turned the motor:garbage cell into a wall contact)."""
POWER_CUT_BRAKES = ("range_min_gap", "range_ttc")


@dataclass
class PowerCut:
    """Whether the e-stop relay cuts the ESC's power: at once when the motor controller holds a forward throttle
    the car no longer asks for (`health.OutputReadback.held_forward`); else once the guard has been, for
    `after_s` without a break, in a stop of POWER_CUT_STOPS, or in a raw-range brake while that range still
    closes faster than `closing_mps` (a brake the wheels ignore). The cut latches until the runtime restarts: an
    e-stop is reset by a person who has looked at the car. `after_s` 0: never cut."""

    after_s: float
    closing_mps: float
    since_s: float | None = None
    """When the current unbroken run of such states began (None: not in one)."""
    cut_s: float | None = None
    """When the power was cut (None: it was not)."""
    reason: str | None = None
    """The guard state that cut it."""

    @property
    def cut(self) -> bool:
        return self.cut_s is not None

    def update(self, now_s: float, state: str, range_closing_mps: float, outputs_held: bool = False) -> bool:
        """One guard tick: True while the power is (now) cut."""
        if self.cut:
            return True
        if outputs_held and self.after_s > 0.0:
            self.cut_s, self.reason = now_s, "outputs_held"
            return True
        ignored = state in POWER_CUT_STOPS or (state in POWER_CUT_BRAKES and range_closing_mps > self.closing_mps)
        if not ignored or self.after_s <= 0.0:
            self.since_s = None
            return False
        if self.since_s is None:
            self.since_s = now_s
        if now_s - self.since_s >= self.after_s:
            self.cut_s, self.reason = now_s, state
        return self.cut

    def view(self) -> dict:
        return {"cut": self.cut, "reason": self.reason,
                "cut_s": None if self.cut_s is None else round(self.cut_s, 3)}


def neutral_command() -> GuardedCommand:
    return GuardedCommand(0.0, 0.0, "neutral")
