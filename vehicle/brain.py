"""The car's decisions, without I/O: estimate -> fuse -> decide -> guard on plain inputs.

`CarBrain` holds the estimator, the controller and the safety guard. The runtime feeds it what the
drivers and peers gave this tick; `vehicle.replay` feeds it the same inputs from a log. Every input
and output crosses as plain data (`Sample`, `Belief` messages, `Decision`), so the log holds all of it.

What the brain adds for safety (`SafetyMonitor`), from the car's own sensors and the track map only:
- the range brake's input: the raw front range against the wall range the map predicts at the car's pose,
  spread over the pose uncertainty (`wall_range_spread`): nearer than the nearest predicted wall is an
  obstacle; farther than the farthest one, most of the time, is a beam that sees through walls (implausible);
- front-beam health over time (device health from the runtime, stuck or implausible readings); every other
  beam that repeats its reading safety.front_stuck_samples times in a row while the car is told to move is
  stuck too (the runtime checks the front one), and so is one that repeats it beam_stuck_fast_samples times
  while the wall range the map predicts for it moved by beam_stuck_change_m: the estimator stops taking it
  and it keeps no lane; so is one whose readings lag the map's prediction at the belief by more than
  safety.beam_lag_max_s relative to the car's other beams (a late beam: `relative_lag`);
- estimator consistency: IMU updates rejected tick after tick (a stuck or wrong IMU, or a car that does not
  move as commanded: a dead motor) -> `estimator_inconsistent`, held for `inconsistent_hold_s`; begun
  `inconsistent_latch_events` times within `inconsistent_latch_window_s`, the stop latches
  (`inconsistent_latched`, `SafetyMonitor.note_inconsistent`) until the runtime restarts;
- actuator faults: while motor writes fail the prediction stops trusting the command (the Maestro holds
  its last target until its serial timeout, then neutral) and the speed variance grows;
- zero-speed odometry: commanded speed 0 for `zero_speed_after_s` and a quiet IMU (or none to ask) pin the
  belief's speed and yaw rate to 0, so a stopped car's belief does not drift into the car behind;
- along-track re-localisation: once the estimator was inconsistent, the belief's along-track motion since a
  little before it (`relocalise_lookback_s`) is not backed by the IMU (a dead motor: the belief ran on while
  the car stood). Its position along the track is then suspect, and a front beam that sees farther than the
  walls at that pose is no evidence against the beam. Standing (zero speed), the car looks for the along-track
  offset, back over at most the distance the belief moved unverified, at which the map explains the front and
  side beams, and takes it if it is one place (`_relocalise`). Only backwards: the predicted walls move away, so the
  range brake sees more obstacles, never fewer, and a reading nearer than the walls is never explained away.
  Without an inconsistency a beam that sees through the walls stays implausible (`front_fault`): a broken
  beam is not taken for a wrong pose.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from marlcc.shared import belief as belief_codec
from marlcc.shared import estimation, sensors
from marlcc.shared.model import curvature_from_steering
from marlcc.shared.track import to_world
from marlcc.vehicle import control, features
from marlcc.vehicle.config import CarConfig
from marlcc.vehicle.estimator import BeliefEstimator
from marlcc.vehicle.peers import FusedNeighbour, fuse_neighbour
from marlcc.vehicle.policy import OnnxPolicy
from marlcc.vehicle.safety import GuardedCommand, GuardInputs, PowerCut, SafetyGuard


@dataclass
class Sample:
    """What the devices gave since the previous tick (SI units, body axes)."""

    imu_accel_xy: list[float] | None = None
    """Mean body acceleration (x, y) of the packets since the previous tick, or None."""
    imu_gyro_z: float | None = None
    """Mean yaw rate of those packets, or None."""
    ranges_new: dict[str, float] = field(default_factory=dict)
    """Mount -> newest range that arrived since the previous tick."""
    ranges_fresh: dict[str, float] = field(default_factory=dict)
    """Mount -> latest range not older than safety.ranges_stale_s."""
    front_closing_mps: float = 0.0
    """Rate at which the front range shrinks (from its last two readings)."""
    imu_age_s: float = math.inf
    ranges_age_s: float = math.inf
    device_health: dict[str, str] = field(default_factory=dict)
    """Device name (imu, ultrasonic.<mount>) -> its health state (`health.DeviceRate`: ok or why not)."""
    front_rate_ok: bool = True
    """front_closing_mps comes from two consecutive readings of one continuous target (no jump between them)."""
    actuator_ok: bool = True
    """The previous motor write went out, in time, and the outputs follow the targets."""
    outputs_held: bool = False
    """The Maestro's answered outputs stand still with the throttle above its target (`health.OutputReadback`):
    it holds a forward throttle the car no longer asks for."""

    def to_dict(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: dict) -> Sample:
        ages = {k: (math.inf if d[k] in (None, "inf") else float(d[k])) for k in ("imu_age_s", "ranges_age_s")}
        return cls(d["imu_accel_xy"], d["imu_gyro_z"], dict(d["ranges_new"]), dict(d["ranges_fresh"]),
                   d["front_closing_mps"], **ages, device_health=dict(d.get("device_health", {})),
                   front_rate_ok=bool(d.get("front_rate_ok", True)), actuator_ok=bool(d.get("actuator_ok", True)),
                   outputs_held=bool(d.get("outputs_held", False)))

    def healthy(self, device: str) -> bool:
        """The device is healthy (a device the runtime gave no health for counts as healthy: old logs)."""
        return self.device_health.get(device, "ok") == "ok"


LATERAL_MOUNTS = ("left", "right", "front_left", "front_right")
FORWARD_MOUNTS = ("front", "front_left", "front_right")
"""The beams the range brake watches."""
FORWARD_CORRIDOR_M = 0.08
"""An angled beam's obstacle counts when it lies within the car's half width plus this of the car's axis."""
LANE_EDGE_MARGIN_M = 0.08
"""An angled beam's obstacle also counts when the map puts it this far inside the own lane's edges, ahead."""
LANE_LOOKAHEAD_M = 2.0
"""How far along the own lane ahead such an obstacle counts."""
UNUSABLE = ("high_rate", "byte_rate", "errors", "stuck", "implausible")
"""Beam health states whose readings the estimator does not take (a low rate still gives good readings)."""
YAW_RESIDUAL_TICKS = 20
"""Ticks over which the IMU's yaw rate and along-track acceleration are held against the command's (1 s at 20 Hz)."""
SPEED_WINDOW_TICKS = 40
"""Ticks over which the IMU's integrated along-track acceleration is held against the believed speed (2 s)."""
RELOCALISE_MOUNTS = ("front", "left", "right")
"""The beams a re-localisation fits: the front one places the car along the track, the side ones check it (the
crossing's openings); all three are nearly blind to a heading error of a tenth of a radian, the angled ones are
not (a belief that ran on through a curve has one)."""
RELOCALISE_STEP_M = 0.04
"""Spacing of the along-track offsets `_relocalise` tries (a fit spans about 0.35 m: 3 sigma either side)."""
RELOCALISE_PERIOD_S = 0.5
"""At most one re-localisation attempt per this (100 poses, 3 rays a beam: about 15 ms here)."""
LAG_MAX_RATE_MPS = 2.0
"""A predicted range rate above this is a ray that switched walls (an edge), not motion: not fitted."""
LAG_MAX_INNOVATION_M = 0.3
"""A reading this far from the walls' range at the belief sees something else (a car, an opening): not fitted."""
LAG_MAX_INTERVAL_S = 0.3
"""Two readings of a beam further apart than this give no predicted range rate."""
THROUGH_WALL_WINDOW = 30
"""Front readings over which seeing through walls is judged (3 s at 10 Hz; a belief that is briefly off makes a
good beam look through a wall for a second or so); more than two thirds of them: implausible."""


def beam_lag_s(pairs, min_excitation_m2ps2: float = 0.0) -> float | None:
    """The delay (s) of a beam's readings behind the ranges the map predicts at the belief, from (innovation,
    predicted range rate) pairs: a reading tau late is the range of tau ago, r - tau * r', so the innovation is
    -tau * r' and tau = -sum(innovation * r') / sum(r'^2) (least squares). None while sum(r'^2) is at most
    min_excitation_m2ps2 (or 0): where the beam's wall does not move (a straight) a delay is unobservable, and
    harmless. An along-track error of the belief looks like a delay too (a belief ahead of the car: the readings
    are the ranges of behind it), but on every beam alike (`CarBrain.relative_lag`)."""
    num = den = 0.0
    for innovation, rate in pairs:
        num -= innovation * rate
        den += rate * rate
    if den <= max(min_excitation_m2ps2, 0.0) or den == 0.0:
        return None
    return num / den


@dataclass
class SafetyMonitor:
    """Belief-free safety state of one car, updated every tick by `CarBrain` (see the module docstring)."""

    time_s: float = 0.0
    imu_rejects_in_row: int = 0
    inconsistent_until_s: float = -math.inf
    front_bad_since_s: float | None = None
    through_wall: deque = field(default_factory=lambda: deque(maxlen=THROUGH_WALL_WINDOW))
    zero_command_since_s: float | None = None
    last_actuator_ok_s: float = 0.0
    wall_min_m: float = sensors.ULTRASONIC_MAX_M
    wall_max_m: float = sensors.ULTRASONIC_MAX_M
    range_obstacle_m: float | None = None
    range_closing_mps: float = 0.0
    inconsistent_events: int = 0
    inconsistent_starts: deque = field(default_factory=deque)
    """Times at which the estimator_inconsistent stops of the latch window began."""
    latched_s: float | None = None
    """When the inconsistency stop latched (None: it has not)."""
    inconsistent_reasons: dict = field(default_factory=dict)
    """Check -> ticks it failed while the estimator was judged inconsistent (accel, gyro, accel_bias, yaw_bias,
    speed_unbacked, imu_gated): which of the IMU checks stops a car."""
    yaw_residuals: deque = field(default_factory=lambda: deque(maxlen=YAW_RESIDUAL_TICKS))
    """IMU yaw rate minus the applied commands' yaw rate (`yaw_model_radps`), the last second of ticks."""
    yaw_model_radps: float = 0.0
    """The yaw rate the applied commands give through the model's yaw lag (`_yaw_biased`), open loop."""
    accel_residuals: deque = field(default_factory=lambda: deque(maxlen=YAW_RESIDUAL_TICKS))
    """IMU along-track acceleration minus the one the belief and the command predict, the last second of ticks."""
    speed_window: deque = field(default_factory=lambda: deque(maxlen=SPEED_WINDOW_TICKS))
    """(believed speed before the tick, IMU along-track acceleration x dt) of the last ticks with an IMU sample."""
    odometer_m: float = 0.0
    """Along-track distance the belief has moved since start (the sum of |ds| over ticks)."""
    odometer_log: deque = field(default_factory=deque)
    """(time, odometer) of the last safety.relocalise_lookback_s."""
    suspect_from_m: float | None = None
    """Odometer reading since which the belief's along-track motion is suspect (None: not suspect)."""
    relocalise_tried_s: float = -math.inf
    repeats: dict = field(default_factory=dict)
    """Mount -> (its last reading, how many readings in a row repeated it while the car was told to move)."""
    lag_pairs: dict = field(default_factory=dict)
    """Mount -> deque of (innovation, predicted range rate) of its latest readings (`beam_lag_s`)."""
    lag_fits: dict = field(default_factory=dict)
    """Mount -> its fitted delay at its latest reading (`beam_lag_s`; None: not enough excitation)."""
    lag_last: dict = field(default_factory=dict)
    """Mount -> (time, wall range the map predicted at the belief) of its previous reading."""
    lag_peak: dict = field(default_factory=dict)
    """Mount -> the largest relative delay fitted so far (`CarBrain.relative_lag`; diagnostics)."""
    delayed_ticks: dict = field(default_factory=dict)
    """Mount -> readings at which it was judged delayed (false alarms show here)."""
    delayed: set = field(default_factory=set)
    """Beams whose readings lag the map's prediction by more than safety.beam_lag_max_s (`CarBrain.relative_lag`)."""
    relocalise_attempts: int = 0
    relocalisations: int = 0
    verified_in_place: int = 0
    """Suspect poses the ranges explained where the belief was, among other places (a loop, where every place
    along the arc gives the same ranges): kept, not moved."""

    def vouch_for_pose(self) -> None:
        """The ranges placed the car again: its pose is no longer suspect, and the front beam's history of
        seeing through walls (judged at the suspect pose) is forgotten."""
        self.suspect_from_m = None
        self.through_wall.clear()

    def note_inconsistent(self, latch_events: int, window_s: float) -> None:
        """An estimator_inconsistent stop begins now; the latch_events-th within window_s latches the stop
        (`latched_s`; latch_events 0: never)."""
        self.inconsistent_events += 1
        self.inconsistent_starts.append(self.time_s)
        while self.inconsistent_starts and self.inconsistent_starts[0] < self.time_s - window_s:
            self.inconsistent_starts.popleft()
        if self.latched_s is None and 0 < latch_events <= len(self.inconsistent_starts):
            self.latched_s = self.time_s

    def front_implausible(self) -> bool:
        n = len(self.through_wall)
        return n >= THROUGH_WALL_WINDOW // 2 and 3 * sum(self.through_wall) > 2 * n

    def view(self) -> dict:
        return {"range_obstacle_m": self.range_obstacle_m, "wall_min_m": round(self.wall_min_m, 3),
                "wall_max_m": round(self.wall_max_m, 3), "front_implausible": self.front_implausible(),
                "estimator_consistent": self.time_s >= self.inconsistent_until_s,
                "inconsistent_events": self.inconsistent_events,
                "inconsistent_latched": self.latched_s is not None,
                "inconsistent_reasons": dict(self.inconsistent_reasons),
                "pose_suspect": self.suspect_from_m is not None, "beams_delayed": sorted(self.delayed),
                "beam_lag_peak_s": {m: round(v, 3) for m, v in sorted(self.lag_peak.items())},
                "beam_delayed_readings": dict(sorted(self.delayed_ticks.items())),
                "relocalisations": self.relocalisations, "verified_in_place": self.verified_in_place}


@dataclass(frozen=True)
class Decision:
    observation: np.ndarray | None
    """The policy's input (None under the classical controller)."""
    virtual: np.ndarray
    """nu = (s'', d'') the controller asked for, m/s^2."""
    command: np.ndarray
    """u = [v_cmd, kappa_cmd] after feedback linearization and saturation."""
    steering_rad: float
    controller: str
    """Which controller produced it: policy | cacc | cacc-fallback."""


class CarBrain:
    def __init__(self, cfg: CarConfig, policy: OnnxPolicy | None = None) -> None:
        self.cfg = cfg
        self.params = cfg.vehicle
        self.track = cfg.track_map
        self.lap_m = self.track.length_m if self.track.closed else None
        c = cfg.car
        z0 = np.array([c.start_s_m, c.start_d_m, 0.0, 0.0, 0.0])
        P0 = np.diag([c.start_std_m**2, c.start_std_m**2, 0.1**2, 0.05**2, 0.05**2])
        self.estimator = BeliefEstimator(self.params, self.track, z0, P0)
        self.policy = policy
        self.guard_state = SafetyGuard(cfg.safety, self.params)
        self.power_cut = PowerCut(cfg.safety.estop_after_s, cfg.safety.estop_closing_mps)
        """Whether the e-stop relay cuts the ESC's power (the runtime drives the relay, where the car has one)."""
        self.applied = np.zeros(2)
        """u = [v_cmd, kappa_cmd] applied since the last command (drives the prediction)."""
        self.written = np.zeros(2)
        """The command of the latest motor write that went out (what the Maestro holds)."""
        self.prev_virtual = np.zeros(2)
        self.ahead: features.Ahead = features.NOTHING_AHEAD
        self.neighbours: list[FusedNeighbour] = []
        """The cars fused at the latest tick (`fuse`)."""
        self.conflict = features.next_conflict(c.start_s_m, [], self.track, cfg.cacc.zone_m)
        self.fallbacks = 0
        self.monitor = SafetyMonitor()

    # ------------------------------------------------------------------ estimate
    def estimate(self, dt: float, sample: Sample) -> None:
        """UKF: predict under the applied command, then whatever sensors have new data (else predict only);
        the consistency, actuator and zero-speed bookkeeping of `SafetyMonitor`."""
        est, lim, mon = self.estimator, self.cfg.safety, self.monitor
        mon.time_s += dt
        if sample.actuator_ok:  # the command of the previous tick went out: the Maestro applies it
            mon.last_actuator_ok_s = mon.time_s
            self.written = self.applied.copy()
        elif mon.time_s - mon.last_actuator_ok_s > lim.actuator_timeout_s:
            self.written = np.array([0.0, self.written[1]])  # the Maestro's timeout: throttle home, steering held
        if self.unpowered_for_s() >= 0.0:  # the ESC has no power: the car rolls to a stop
            self.written = np.array([0.0, self.written[1]])
        self.applied = self.written
        s_before, v_before = float(est.mean[0]), float(est.mean[3])
        est.predict(dt, self.applied)
        if not sample.actuator_ok:
            est.inflate_speed(lim.actuator_speed_std_mps**2 * dt)
        if sample.imu_accel_xy is not None and sample.imu_gyro_z is not None:
            checks = (self._imu_mismatch(sample), self._yaw_biased(sample, dt) and "yaw_bias",
                      self._speed_unbacked(sample, dt, v_before) and "speed_unbacked")  # each keeps its window
            result = est.update_imu(np.asarray(sample.imu_accel_xy), sample.imu_gyro_z, self.applied)
            reasons = [r for r in (*checks, result.used == 0 and "imu_gated") if r]
            mon.imu_rejects_in_row = mon.imu_rejects_in_row + 1 if reasons else 0
            if mon.imu_rejects_in_row >= lim.imu_reject_ticks:
                if mon.time_s >= mon.inconsistent_until_s:
                    mon.note_inconsistent(lim.inconsistent_latch_events, lim.inconsistent_latch_window_s)
                for r in reasons:
                    mon.inconsistent_reasons[r] = mon.inconsistent_reasons.get(r, 0) + 1
                if mon.suspect_from_m is None:  # from before the checks could see it (the 1-s means, 4 ticks)
                    mon.suspect_from_m = mon.odometer_log[0][1] if mon.odometer_log else mon.odometer_m
                mon.inconsistent_until_s = mon.time_s + lim.inconsistent_hold_s
        else:
            mon.speed_window.clear()  # the integral needs every tick's acceleration
        self._observe_beams(sample)
        ranges = {m: r for m, r in sample.ranges_new.items()
                  if self.usable(sample, m) and not (m == "front" and mon.front_implausible())}
        if ranges:
            est.update_ranges(ranges, self._ahead_for_estimator(dt), self._known_cars(dt))
        if self._zero_speed(sample):
            est.update_zero_speed()
            if mon.suspect_from_m is not None:
                self._relocalise(sample)
        self._log_odometer(s_before)

    def _observe_beams(self, sample: Sample) -> None:
        """Count each beam's bit-identical readings in a row while the car is told to move (the front beam's
        stuck check is the runtime's; a beam at its maximum repeats whenever nothing is in range), with the range
        the map predicts at the belief for the first of them and for the latest; and feed the lag check
        (`_observe_lag`) with the same predictions."""
        moving = self.applied[0] > 0.0
        names = [m for m, r in sample.ranges_new.items() if m != "front" and r < sensors.ULTRASONIC_MAX_M]
        expected = dict(zip(names, self.estimator.ranges_along(np.zeros(1), names)[0], strict=True)) if names else {}
        for m in names:
            r, now = sample.ranges_new[m], float(expected[m])
            last, n, first, _ = self.monitor.repeats.get(m, (None, 0, now, now))
            if r != last:
                self.monitor.repeats[m] = (r, 0, now, now)
            elif moving:
                self.monitor.repeats[m] = (r, n + 1, first, now)
            self._observe_lag(m, r, now)

    def _observe_lag(self, mount: str, reading_m: float, expected_m: float) -> None:
        """One reading of a side or angled beam against the wall range the map predicts at the belief (before this
        tick's range update): its innovation and the predicted range rate since the beam's previous reading join
        the beam's lag window. A beam whose delay relative to the car's other beams (`relative_lag`) exceeds
        safety.beam_lag_max_s is delayed, and not used by the estimator, until it is below half of that. A
        side-front reading 0.2 s late passed the per-beam gate through the curves, pulled a car's belief 1 m
        along the track and the car into the wall (the fault matrix, until this check)."""
        mon, lim = self.monitor, self.cfg.safety
        if lim.beam_lag_max_s <= 0.0:
            return
        previous = mon.lag_last.get(mount)
        mon.lag_last[mount] = (mon.time_s, expected_m)
        if previous is None or not 0.0 < mon.time_s - previous[0] <= LAG_MAX_INTERVAL_S:
            return
        rate = (expected_m - previous[1]) / (mon.time_s - previous[0])
        innovation = reading_m - expected_m
        if abs(rate) > LAG_MAX_RATE_MPS or abs(innovation) > LAG_MAX_INNOVATION_M:
            return
        pairs = mon.lag_pairs.setdefault(mount, deque(maxlen=lim.beam_lag_window))
        pairs.append((innovation, rate))
        mon.lag_fits[mount] = beam_lag_s(pairs, lim.beam_lag_min_excitation_m2ps2)
        lag = self.relative_lag(mount)
        if lag is None:
            return
        mon.lag_peak[mount] = max(lag, mon.lag_peak.get(mount, -math.inf))
        if lag > lim.beam_lag_max_s:
            mon.delayed_ticks[mount] = mon.delayed_ticks.get(mount, 0) + 1
            mon.delayed.add(mount)
        elif lag < 0.5 * lim.beam_lag_max_s:
            mon.delayed.discard(mount)

    def relative_lag(self, mount: str) -> float | None:
        """The beam's fitted delay (`beam_lag_s`) less the median of the car's other beams' (0 if none has a fit):
        an along-track error of the belief looks like the same delay on every beam (a late beam that pulled the
        belief makes its on-time neighbours look late or early too), a late beam like its own. None without a
        fit of its own."""
        lags = self.monitor.lag_fits
        own = lags.get(mount)
        if own is None:
            return None
        others = [lag for m, lag in lags.items() if m != mount and lag is not None]
        return own - (float(np.median(others)) if others else 0.0)

    def usable(self, sample: Sample, mount: str) -> bool:
        """The estimator takes the beam's readings: they are `genuine` and not delayed."""
        return self.genuine(sample, mount) and mount not in self.monitor.delayed

    def genuine(self, sample: Sample, mount: str) -> bool:
        """The beam's readings are ranges (late ones too): its device health is not UNUSABLE and it is not stuck.
        The range brake takes them: a late range still adds caution."""
        return sample.device_health.get(f"ultrasonic.{mount}", "ok") not in UNUSABLE and not self.stuck(mount)

    def stuck(self, mount: str) -> bool:
        """A beam other than the front one repeated itself while the car moved: front_stuck_samples times, or
        beam_stuck_fast_samples times while the range the map predicts for it changed by beam_stuck_change_m
        (a live beam would have followed; a stuck one drags the belief to its frozen value meanwhile)."""
        if mount == "front" or mount not in self.monitor.repeats:
            return False
        _, n, first, now = self.monitor.repeats[mount]
        lim = self.cfg.safety
        return n >= lim.front_stuck_samples or (n >= lim.beam_stuck_fast_samples
                                                and abs(now - first) >= lim.beam_stuck_change_m)

    def _log_odometer(self, s_before: float) -> None:
        mon, est = self.monitor, self.estimator
        mon.odometer_m += abs(float(est.residual_x(est.mean, np.array([s_before, 0.0, 0.0, 0.0, 0.0]))[0]))
        mon.odometer_log.append((mon.time_s, mon.odometer_m))
        while mon.odometer_log[0][0] < mon.time_s - self.cfg.safety.relocalise_lookback_s:
            mon.odometer_log.popleft()

    def _relocalise(self, sample: Sample) -> bool:
        """Re-localise a standing car along the track from its ranges (module docstring). The offsets tried
        run from 0 back to the distance the belief moved since it became suspect (plus safety.relocalise_margin_m,
        at most safety.relocalise_max_m),
        at the belief's world heading on one attempt (a car that stood while its belief ran on did not turn: its
        heading error is the lane's heading change over the offset, `heading_error_at`) and aligned with the lane
        on the next (a car standing in its lane nearly is). One fits when
        every usable beam of RELOCALISE_MOUNTS (health, a new reading below the sensor's maximum, the front among
        them) lies within 3 sigma of what the map gives there (sigma: the range noise and
        safety.relocalise_std_m together). If the fitting offsets lie in one place (within 4 x 3 sigma of
        each other), the best is taken with std safety.relocalise_std_m and the front beam's history of
        seeing through walls (judged at the old pose) is forgotten. If they lie in several (a loop: every place
        along the arc gives the same ranges) and the belief's own pose (at its own heading) is one of them, the
        belief is kept and no longer suspect (`verified_in_place`); if it is not, nothing changes (the car stays
        in pose_suspect). True if the pose is no longer suspect."""
        mon, lim, est = self.monitor, self.cfg.safety, self.estimator
        if mon.time_s - mon.relocalise_tried_s < RELOCALISE_PERIOD_S:
            return False
        ranges = {m: r for m, r in sample.ranges_new.items()
                  if m in RELOCALISE_MOUNTS and m in est.mounts and r < sensors.ULTRASONIC_MAX_M
                  and sample.device_health.get(f"ultrasonic.{m}", "ok") not in UNUSABLE}
        if "front" not in ranges:
            return False
        mon.relocalise_tried_s = mon.time_s
        mon.relocalise_attempts += 1
        heading = None if mon.relocalise_attempts % 2 else 0.0
        reach = min(mon.odometer_m - mon.suspect_from_m + lim.relocalise_margin_m, lim.relocalise_max_m)
        offsets = -np.arange(0.0, reach + RELOCALISE_STEP_M, RELOCALISE_STEP_M)
        names = list(ranges)
        residual = est.ranges_along(offsets, names, heading) - np.array([ranges[m] for m in names])
        tolerance = 3.0 * math.hypot(est.noise.range_std_m, lim.relocalise_std_m)
        fits = np.all(np.abs(residual) < tolerance, axis=1)
        if not fits.any():
            return False
        if np.ptp(offsets[fits]) > 4.0 * tolerance:  # more than one place: the belief's own is good enough or none
            if heading is not None or not fits[0]:  # its own place at its own heading, not the lane-aligned try
                return False
            mon.vouch_for_pose()  # the map explains the beams where the car believes it is: verified in place
            mon.verified_in_place += 1
            return True
        cost = np.where(fits, np.sum(residual * residual, axis=1), np.inf)
        est.relocalise_along(float(offsets[int(np.argmin(cost))]), lim.relocalise_std_m, heading)
        mon.vouch_for_pose()
        mon.relocalisations += 1
        return True

    def _imu_mismatch(self, sample: Sample) -> str | None:
        """The name of the check (accel, gyro, accel_bias; None: none) by which the IMU disagrees with what the
        belief and the command predict it reads (before the update): the
        along-track acceleration (limited as the motor limits it) or the yaw rate, beyond the config's bounds, or
        the acceleration on average over the last second beyond safety.imu_accel_bias_mps2. The mean catches a
        dead motor at a start: the command asks for a few tenths of a m/s^2 that never come, under the per-tick
        bound every tick (once the belief's speed reaches the command an IMU reading 0 agrees with it)."""
        lim, p = self.cfg.safety, self.params
        pred = estimation.hx_imu(self.estimator.mean, self.applied, p)
        accel = min(max(float(pred[0]), -p.max_accel_mps2), p.max_accel_mps2)
        residuals = self.monitor.accel_residuals
        residuals.append(sample.imu_accel_xy[0] - accel)
        accel_biased = (len(residuals) == YAW_RESIDUAL_TICKS
                        and abs(sum(residuals)) > lim.imu_accel_bias_mps2 * YAW_RESIDUAL_TICKS)
        if abs(sample.imu_accel_xy[0] - accel) > lim.imu_accel_mismatch_mps2:
            return "accel"
        if abs(sample.imu_gyro_z - float(pred[2])) > lim.imu_gyro_mismatch_radps:
            return "gyro"
        return "accel_bias" if accel_biased else None

    def _speed_unbacked(self, sample: Sample, dt: float, v_before: float) -> bool:
        """The believed speed (predicted, before the IMU update) exceeds by more than
        safety.imu_speed_mismatch_mps the belief's speed SPEED_WINDOW_TICKS ago plus the IMU's along-track
        acceleration integrated since, while the command does not pull the speed down: the car is slower than it
        is told and believed to be (a dead motor at a start: the IMU reads 0 and the UKF's (v_cmd - v) / tau
        model lets the belief reach the command). One-sided and not while braking: a late tick or a late
        emulated world stretches the integral either way during a hard brake or a start, never this way when
        the motor pushes."""
        window = self.monitor.speed_window
        # dv/dt = a_x + ell r^2: the IMU sits ell ahead of the rear axle and reads the centripetal -ell r^2 too
        # (hx_imu). Without it a car in a loop (r 0.75 rad/s) lost 0.15 m/s of its integral in 2 s, and clean runs
        # stopped cars 40-400 ticks for `speed_unbacked`.
        window.append((v_before, (sample.imu_accel_xy[0] + self.params.ref_offset_m * sample.imu_gyro_z ** 2) * dt))
        if len(window) < SPEED_WINDOW_TICKS:
            return False
        v = float(self.estimator.mean[3])
        integrated = window[0][0] + sum(dv for _, dv in window)
        margin = self.cfg.safety.imu_speed_mismatch_mps
        return v - integrated > margin and float(self.applied[0]) >= v - 0.5 * margin

    def _yaw_biased(self, sample: Sample, dt: float) -> bool:
        """Over the last second the IMU's yaw rate differs on average from the yaw rate the applied command
        gives by more than safety.imu_yaw_bias_radps: a gyro offset (or a car that does not steer as told).
        The command's yaw rate is the model's (`shared.estimation`): v * kappa through the first-order yaw lag
        tau_yaw_s, run open loop from the commands alone (the UKF's yaw-rate state follows the gyro, so a check
        against it misses an offset). Without the lag (v * kappa itself, until 2026-12-20) a fast steering
        reversal read as a bias: on the oval's chicane (commands up to 1.1-1.9 1/m at 0.9 m/s) the 1-s mean
        residual of cars that drove as told reached 0.20 rad/s (0.10 with the lag), the cars judged their
        estimators inconsistent, relocalised, and their beliefs ran 0.3-0.9 m off (oval seeds 2 and 3)."""
        mon, lim = self.monitor, self.cfg.safety
        target = float(self.estimator.mean[3]) * float(self.applied[1])
        keep = math.exp(-dt / self.params.tau_yaw_s) if dt > 0.0 else 1.0
        mon.yaw_model_radps = target + (mon.yaw_model_radps - target) * keep
        mon.yaw_residuals.append(sample.imu_gyro_z - mon.yaw_model_radps)
        return (len(mon.yaw_residuals) == YAW_RESIDUAL_TICKS
                and abs(sum(mon.yaw_residuals)) > lim.imu_yaw_bias_radps * YAW_RESIDUAL_TICKS)

    def unpowered_for_s(self) -> float:
        """How long the e-stop relay has had the ESC unpowered (-inf: it has not; a car without a relay never is)."""
        cut_s = self.power_cut.cut_s
        if cut_s is None or not self.cfg.devices.relay:
            return -math.inf
        return self.monitor.time_s - cut_s

    def _zero_speed(self, sample: Sample) -> bool:
        """The ESC has been unpowered for safety.unpowered_stop_s; or what the Maestro holds (`applied`: the last
        command that went out, neutral after its timeout) has been 0 long enough for the car to have stopped, and
        the IMU is quiet. A late or failed write does not restart
        the wait: the Maestro still holds the 0 it had (a fleet test's car lost a third of its zero-speed ticks to
        late writes on a loaded machine)."""
        lim, mon = self.cfg.safety, self.monitor
        if self.unpowered_for_s() >= lim.unpowered_stop_s:
            return True  # no power to the wheels for long enough to have coasted to a stop: an IMU cannot say more
        if self.applied[0] > 0.0:
            mon.zero_command_since_s = None
            return False
        if mon.zero_command_since_s is None:
            mon.zero_command_since_s = mon.time_s
        if mon.time_s - mon.zero_command_since_s < lim.zero_speed_after_s:
            return False
        if sample.imu_accel_xy is None or sample.imu_gyro_z is None or not sample.healthy("imu"):
            return True  # no IMU to ask: the command (and the Maestro's neutral) is all the odometry there is
        return (abs(sample.imu_gyro_z) < lim.quiet_gyro_radps
                and max(abs(a) for a in sample.imu_accel_xy) < lim.quiet_accel_mps2)

    def _known_cars(self, dt: float) -> np.ndarray:
        """World (x, y, heading) [M, 3] of the cars fused last tick, carried along their lane by dt: the range
        model's known cars (`BeliefEstimator.update_ranges`)."""
        if not self.neighbours:
            return np.zeros((0, 3))
        z = np.stack([n.mean for n in self.neighbours])
        s = z[:, 0] + z[:, 3] * dt
        if self.lap_m is not None:
            s = s % self.lap_m
        x, y, centre = to_world(self.estimator.arrays, s, z[:, 1])
        return np.stack([x, y, centre + z[:, 2]], axis=1)

    def _ahead_for_estimator(self, dt: float) -> float | None:
        """Along-track position of the believed car ahead at the end of this tick (None: none)."""
        a = self.ahead
        return None if a.car_id is None else a.s_m + a.speed_mps * dt

    def valid(self) -> bool:
        return self.estimator.is_valid(self.cfg.safety.max_position_std_m)

    def own_message(self, seq: int, wall_s: float) -> belief_codec.Belief:
        est = self.estimator
        return belief_codec.Belief(
            car_id=self.cfg.car.id, seq=seq, stamp_s=wall_s, mean=est.mean, cov=est.cov,
            path_id=self.cfg.car.path_id, valid=self.valid(), target_speed_mps=self.cfg.car.target_speed_mps,
            accel_along_mps2=float(self.prev_virtual[0]), accel_lateral_mps2=float(self.prev_virtual[1]),
        )

    # ------------------------------------------------------------------ fuse
    def fuse(self, peers: list[belief_codec.Belief], wall_s: float, sample: Sample) -> list[FusedNeighbour]:
        """Age-compensate the neighbours' beliefs; find the car ahead (gap fused with the front range) and
        the next conflict point with its partner."""
        neighbours = [fuse_neighbour(m, wall_s, self.lap_m) for m in peers if m.valid]
        self.neighbours = neighbours
        est = self.estimator
        own = est.mean
        self.ahead = features.find_ahead(own, float(est.cov[0, 0]), neighbours, self.track, self.params,
                                         sample.ranges_fresh.get("front"), est.expected_wall_range.get("front"),
                                         sample.front_closing_mps, est.noise.range_std_m)
        self.conflict = features.next_conflict(float(own[0]), neighbours, self.track, self.cfg.cacc.zone_m)
        self._range_obstacle(sample)
        return neighbours

    def wall_range_spread(self, mounts: tuple[str, ...] = ("front",)) -> dict[str, tuple[float, float]]:
        """Mount -> (nearest, farthest) wall range the map predicts over the pose uncertainty: the belief mean
        moved by +-2 std (floored by safety.wall_pose_std_m / wall_heading_std_rad) along s, d and heading."""
        est, lim = self.estimator, self.cfg.safety
        std = est.std()
        spread = 2.0 * np.array([max(std[0], lim.wall_pose_std_m), max(std[1], lim.wall_pose_std_m),
                                 max(std[2], lim.wall_heading_std_rad)])
        poses = np.repeat(est.mean[None, :], 7, axis=0)
        for i in range(3):
            poses[1 + 2 * i, i] += spread[i]
            poses[2 + 2 * i, i] -= spread[i]
        walls = est.expected_ranges(poses, list(mounts))
        return {m: (float(walls[:, k].min()), float(walls[:, k].max())) for k, m in enumerate(mounts)}

    def _range_obstacle(self, sample: Sample) -> None:
        """The range brake's obstacle from the raw forward ranges and the map, and the front beam's plausibility.

        The front beam: a range nearer than the nearest predicted wall (less a margin) is an obstacle at that
        gap, closing at the range's rate (at the own speed when the target just appeared). The angled beams
        (front_left, front_right) guard the front corners: a reading nearer than their walls whose point lies
        within the car's width (plus FORWARD_CORRIDOR_M), or that the map puts in the own lane ahead at the
        believed pose (`_in_lane_ahead`: round a bend the lane runs into an angled beam's line), is an
        obstacle at its forward distance, closing at the own speed (taken as standing)."""
        mon, lim, est = self.monitor, self.cfg.safety, self.estimator
        mounts = tuple(m for m in FORWARD_MOUNTS if m in sample.ranges_fresh and m in est.mounts)
        mon.range_obstacle_m, mon.range_closing_mps = None, 0.0
        own = max(float(est.mean[3]), 0.0)
        if mounts:
            spread = self.wall_range_spread(mounts)
            for m in mounts:
                r, (wall_min, wall_max) = sample.ranges_fresh[m], spread[m]
                if m == "front":
                    mon.wall_min_m, mon.wall_max_m = wall_min, wall_max
                    if m in sample.ranges_new and wall_max < sensors.ULTRASONIC_MAX_M - 0.5:
                        mon.through_wall.append(r > wall_max + 3.0 * lim.range_obstacle_margin_m)
                if not (r < sensors.ULTRASONIC_MAX_M and r < wall_min - lim.range_obstacle_margin_m):
                    continue
                mount = est.mounts[m]
                ahead = mount.x_m - self.params.length_m / 2 + r * math.cos(mount.yaw_rad)
                side = mount.y_m + r * math.sin(mount.yaw_rad)
                if (m != "front" and abs(side) > self.params.width_m / 2 + FORWARD_CORRIDOR_M
                        and not self._in_lane_ahead(mount, r)):
                    continue
                closing = (sample.front_closing_mps if sample.front_rate_ok else own) if m == "front" else own
                if mon.range_obstacle_m is None or ahead < mon.range_obstacle_m:
                    mon.range_obstacle_m, mon.range_closing_mps = max(ahead, 0.0), closing
        front_ok = sample.healthy("ultrasonic.front") and not mon.front_implausible()
        if front_ok:
            mon.front_bad_since_s = None
        elif mon.front_bad_since_s is None:
            mon.front_bad_since_s = mon.time_s

    def _in_lane_ahead(self, mount: sensors.Mount, range_m: float) -> bool:
        """Some ray of a beam reading `range_m` ends inside the own lane (LANE_EDGE_MARGIN_M inside its edges)
        within LANE_LOOKAHEAD_M ahead, on the map at the believed pose. This only adds obstacles to the
        belief-free corridor test, never removes one: a belief that is off makes the brake more cautious."""
        est, track = self.estimator, self.track
        s, d, e_psi = (float(v) for v in est.mean[:3])
        x, y, heading = to_world(track.arrays, s, d)
        psi = float(heading) + e_psi
        ox, oy, ang = sensors.beam_origins(np.array([float(x)]), np.array([float(y)]), np.array([psi]), (mount,))
        rays = ang[0, 0] + np.array(sensors.ray_offsets(est.rays_per_beam))
        ps, pd, _ = track.to_track(ox[0, 0] + range_m * np.cos(rays), oy[0, 0] + range_m * np.sin(rays),
                                    np.full_like(rays, psi))
        ahead = ps - s
        if self.lap_m is not None:
            ahead = np.mod(ahead, self.lap_m)
        inside = (np.abs(pd) < track.half_width_m - LANE_EDGE_MARGIN_M) & (ahead > 0.0) & (ahead < LANE_LOOKAHEAD_M)
        return bool(np.any(inside))

    # ------------------------------------------------------------------ decide
    def observation(self, neighbours: list[FusedNeighbour], sample: Sample) -> np.ndarray:
        est = self.estimator
        return features.encode(features.observation_values(
            est.mean, est.cov, sample.ranges_fresh, self.ahead, self.conflict, neighbours, self.track, self.params,
            self.cfg.car.target_speed_mps, self.prev_virtual))

    def classical(self) -> np.ndarray:
        return control.cacc_virtual(self.estimator.mean, self.ahead, self.conflict, self.cfg.car.target_speed_mps,
                                    self.params, self.cfg.cacc)

    def decide_virtual(
        self, neighbours: list[FusedNeighbour], sample: Sample
    ) -> tuple[np.ndarray | None, np.ndarray, str]:
        """(observation, virtual control, controller name); the classical controller is the fallback."""
        if self.policy is None:
            return None, self.classical(), "cacc"
        obs = self.observation(neighbours, sample)
        nu = self.policy.virtual_control(obs) if np.all(np.isfinite(obs)) else np.full(2, np.nan)
        if not np.all(np.isfinite(nu)):
            self.fallbacks += 1
            return obs, self.classical(), "cacc-fallback"
        if self.cfg.policy.lane_keeping_assist:
            nu = nu + np.array([0.0, control.lane_keeping(self.estimator.mean, self.params, self.cfg.cacc)])
        return obs, nu, "policy"

    def linearize(self, obs: np.ndarray | None, nu: np.ndarray, controller: str) -> Decision:
        u = control.to_command(nu, self.estimator.mean, self.params, self.track)
        return Decision(obs, nu, u, control.wheel_angle(u[1], self.params), controller)

    # ------------------------------------------------------------------ guard
    def guard_inputs(self, sample: Sample) -> GuardInputs:
        mon = self.monitor
        lateral = [f"ultrasonic.{m}" for m in LATERAL_MOUNTS if m in self.cfg.devices.ultrasonic]
        return GuardInputs(
            speed_mps=float(self.estimator.mean[3]), estimator_valid=self.valid(), imu_age_s=sample.imu_age_s,
            ranges_age_s=sample.ranges_age_s, ahead_gap_m=self.ahead.gap_m if self.ahead.present else None,
            ahead_closing_mps=self.ahead.closing_speed_mps,
            range_obstacle_m=mon.range_obstacle_m, range_closing_mps=mon.range_closing_mps,
            front_range_m=sample.ranges_fresh.get("front"),
            corner_range_m=min((r for m, r in sample.ranges_fresh.items()
                                if m in FORWARD_MOUNTS and m != "front" and self.genuine(sample, m)), default=None),
            front_ok=mon.front_bad_since_s is None,
            front_bad_s=0.0 if mon.front_bad_since_s is None else mon.time_s - mon.front_bad_since_s,
            imu_ok=sample.healthy("imu"),
            lateral_ok=not lateral or any(sample.healthy(d) and not self.stuck(m := d.removeprefix("ultrasonic."))
                                          and m not in mon.delayed for d in lateral),
            actuator_ok=sample.actuator_ok,
            estimator_consistent=mon.time_s >= mon.inconsistent_until_s,
            inconsistent_latched=mon.latched_s is not None,
            pose_verified=mon.suspect_from_m is None,
            starting="starting" in sample.device_health.values(),
        )

    def guard(self, decision: Decision, sample: Sample, dt: float) -> GuardedCommand:
        cmd = self.guard_state.apply(float(decision.command[0]), decision.steering_rad, self.guard_inputs(sample), dt)
        self.power_cut.update(self.monitor.time_s, cmd.state, self.monitor.range_closing_mps, sample.outputs_held)
        self.applied = np.array([cmd.speed_mps, float(curvature_from_steering(np.float64(cmd.steering_rad),
                                                                              self.params.wheelbase_m))])
        self.prev_virtual = np.asarray(decision.virtual, float) if cmd.state == "ok" else np.zeros(2)
        return cmd

