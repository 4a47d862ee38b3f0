"""The car's decisions, without I/O: estimate -> fuse -> decide -> guard on plain inputs.

`CarBrain` holds the estimator, the controller and the safety guard. The runtime feeds it what the
drivers and peers gave this tick; `vehicle.replay` feeds it the same inputs from a log. Every input
and output crosses as plain data (`Sample`, `Belief` messages, `Decision`), so the log holds all of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from marlcc.shared import belief as belief_codec
from marlcc.shared.model import curvature_from_steering
from marlcc.vehicle import control, features
from marlcc.vehicle.config import CarConfig
from marlcc.vehicle.estimator import AheadCar, BeliefEstimator
from marlcc.vehicle.peers import FusedNeighbour, fuse_neighbour
from marlcc.vehicle.policy import OnnxPolicy
from marlcc.vehicle.safety import GuardedCommand, GuardInputs, SafetyGuard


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

    def to_dict(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: dict) -> Sample:
        ages = {k: (math.inf if d[k] in (None, "inf") else float(d[k])) for k in ("imu_age_s", "ranges_age_s")}
        return cls(d["imu_accel_xy"], d["imu_gyro_z"], dict(d["ranges_new"]), dict(d["ranges_fresh"]),
                   d["front_closing_mps"], **ages)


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
        self.applied = np.zeros(2)
        """u = [v_cmd, kappa_cmd] applied since the last command (drives the prediction)."""
        self.prev_virtual = np.zeros(2)
        self.ahead: features.Ahead = features.NOTHING_AHEAD
        self.conflict = features.next_conflict(c.start_s_m, [], self.track, cfg.cacc.zone_m)
        self.fallbacks = 0

    # ------------------------------------------------------------------ estimate
    def estimate(self, dt: float, sample: Sample) -> None:
        """UKF: predict under the applied command, then whatever sensors have new data (else predict only)."""
        est = self.estimator
        est.predict(dt, self.applied)
        if sample.imu_accel_xy is not None and sample.imu_gyro_z is not None:
            est.update_imu(np.asarray(sample.imu_accel_xy), sample.imu_gyro_z, self.applied)
        if sample.ranges_new:
            est.update_ranges(sample.ranges_new, self._ahead_for_estimator(dt))

    def _ahead_for_estimator(self, dt: float) -> AheadCar | None:
        a = self.ahead
        if a.car_id is None:
            return None
        return AheadCar(a.car_id, a.s_m + a.speed_mps * dt, a.var_s_m2, a.speed_mps, a.accel_mps2)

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
        est = self.estimator
        own = est.mean
        self.ahead = features.find_ahead(own, float(est.cov[0, 0]), neighbours, self.track, self.params,
                                         sample.ranges_fresh.get("front"), est.expected_wall_range.get("front"),
                                         sample.front_closing_mps, est.noise.range_std_m)
        self.conflict = features.next_conflict(float(own[0]), neighbours, self.track, self.cfg.cacc.zone_m)
        return neighbours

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
        return GuardInputs(
            speed_mps=float(self.estimator.mean[3]), estimator_valid=self.valid(), imu_age_s=sample.imu_age_s,
            ranges_age_s=sample.ranges_age_s, ahead_gap_m=self.ahead.gap_m if self.ahead.present else None,
            ahead_closing_mps=self.ahead.closing_speed_mps,
        )

    def guard(self, decision: Decision, sample: Sample, dt: float) -> GuardedCommand:
        cmd = self.guard_state.apply(float(decision.command[0]), decision.steering_rad, self.guard_inputs(sample), dt)
        self.applied = np.array([cmd.speed_mps, float(curvature_from_steering(np.float64(cmd.steering_rad),
                                                                              self.params.wheelbase_m))])
        self.prev_virtual = np.asarray(decision.virtual, float) if cmd.state == "ok" else np.zeros(2)
        return cmd

