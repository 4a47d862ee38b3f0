"""From a decision to actuator commands.

Both controllers speak the virtual control nu = (s'', d'') of the flat outputs (shared.linearization).
The learned policy outputs it directly; the lane-keeping assist the trainer adds to its d'' by
default (`shared.features.lane_keeping_accel`) is added here too (`policy.lane_keeping_assist`).
The classical controller is the trainer's baseline (trainer/sim/controllers.py) on the car's own
estimates, with the same `shared.features` laws:

- CACC: constant time-headway spacing (`cacc_accel`), limited by the cruise law (`cruise_accel`);
- first-come-first-served crossing (`fcfs_must_yield`): a car that must yield treats a stop point
  `stop_margin_m` before the conflict as a standing car ahead;
- lateral: the lane-keeping law.

`to_command` turns nu into u = [v_cmd, kappa_cmd] by feedback linearization (with actuator
saturation), and `wheel_angle` into the servo's angle.
"""

from __future__ import annotations

import numpy as np

from marlcc.shared import features as shared_features
from marlcc.shared.linearization import command_from_virtual
from marlcc.shared.model import VehicleParams, steering_angle
from marlcc.shared.observation import MAX_SENSED_RANGE_M
from marlcc.shared.track import Track
from marlcc.vehicle.config import CaccSection
from marlcc.vehicle.features import Ahead, Conflict


def lane_keeping(z: np.ndarray, p: VehicleParams, c: CaccSection) -> float:
    """Lateral virtual control d'' back to the lane centre for belief mean z."""
    d_dot = shared_features.lateral_rate(z[2], z[3], z[4], p.ref_offset_m)
    return float(shared_features.lane_keeping_accel(z[1], d_dot, c.lane_keeping_freq_radps, c.lane_keeping_damping))


def leader_terms(speed: float, ahead: Ahead, conflict: Conflict, c: CaccSection) -> tuple[float, float, bool]:
    """(gap, closing speed, present) to follow: the car ahead, or the FCFS stop point when yielding."""
    gap, closing, present = ahead.gap_m, ahead.closing_speed_mps, ahead.present
    if not c.fcfs:
        return gap, closing, present
    must = shared_features.fcfs_must_yield(conflict.distance_m, speed, conflict.other_distance_m,
                                           conflict.other_speed_mps, 1.0 if conflict.other_present else 0.0,
                                           c.clearance_s) > 0.5
    stop_gap = max(conflict.distance_m - c.stop_margin_m, 0.01)
    if must and conflict.distance_m > 0.0 and (not present or stop_gap < gap):
        return stop_gap, speed, True
    return gap, closing, present


def cacc_virtual(z: np.ndarray, ahead: Ahead, conflict: Conflict, target_speed_mps: float, p: VehicleParams,
                 c: CaccSection) -> np.ndarray:
    """The classical controller's virtual control (s'', d'') for belief mean z."""
    speed = float(z[3])
    gap, closing, present = leader_terms(speed, ahead, conflict, c)
    cruise = float(shared_features.cruise_accel(speed, target_speed_mps, c.cruise_gain))
    along = cruise
    if present and gap < 2.0 * MAX_SENSED_RANGE_M:
        follow = float(shared_features.cacc_accel(gap, speed, closing, c.standstill_m, c.headway_s, c.gap_gain,
                                                  c.speed_gain, ahead.accel_mps2, c.feedforward))
        along = min(follow, cruise)
    along = min(max(along, -p.max_accel_mps2), p.max_accel_mps2)
    return np.array([along, lane_keeping(z, p, c)])


def to_command(nu: np.ndarray, z: np.ndarray, p: VehicleParams, track: Track) -> np.ndarray:
    """Feedback linearization of nu at belief z: u = [v_cmd, kappa_cmd], saturated to the actuators."""
    kappa = float(track.curvature_at(z[0]))
    return np.asarray(command_from_virtual(np.asarray(nu, float), np.asarray(z, float), p, kappa), dtype=np.float64)


def wheel_angle(kappa_cmd: float, p: VehicleParams) -> float:
    """Front-wheel angle for a curvature command (bicycle geometry)."""
    return float(steering_angle(np.float64(kappa_cmd), p.wheelbase_m))
