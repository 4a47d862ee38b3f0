"""From a decision to actuator commands.

Both controllers speak the virtual control nu = (s'', d'') of the flat outputs (shared.linearization):
the learned policy outputs it directly; the classical controller computes it from

- CACC (constant time-gap spacing, cooperative feed-forward of the leader's intended acceleration):
  a = gap_gain (gap - standstill - headway v) - speed_gain closing + feedforward a_leader,
  limited above by the cruise law a = cruise_gain (v_target - v);
- lane keeping: d'' = -lateral_gain d - lateral_damping d';
- first-come-first-served crossing: of two cars heading for a conflict point, the one nearer to it goes;
  the other treats the point (less a clearance) as a stopped leader.

`to_command` turns nu into u = [v_cmd, kappa_cmd] by feedback linearization (with actuator
saturation), and `steering_angle` into the servo's angle.
"""

from __future__ import annotations

import math

import numpy as np

from marlcc.shared.linearization import command_from_virtual
from marlcc.shared.model import VehicleParams, steering_angle
from marlcc.shared.track import Track
from marlcc.vehicle.config import CaccSection
from marlcc.vehicle.features import Ahead, Conflict


def spacing_accel(gap_m: float, closing_mps: float, v: float, leader_accel: float, c: CaccSection) -> float:
    """CACC spacing law towards a leader `gap_m` ahead (bumper to bumper)."""
    spacing_error_m = gap_m - (c.standstill_m + c.headway_s * max(v, 0.0))
    return c.gap_gain * spacing_error_m - c.speed_gain * closing_mps + c.feedforward * leader_accel


def must_yield(conflict: Conflict, own_id: int, c: CaccSection) -> bool:
    """FCFS at a crossing: yield when another car is nearer to the point (ties: lower id goes first)."""
    if conflict.other_id is None or conflict.distance_m > c.crossing_zone_m + 1.0:
        return False
    if conflict.other_distance_m > c.crossing_zone_m + 1.0:
        return False
    mine = (conflict.distance_m, own_id)
    theirs = (conflict.other_distance_m, conflict.other_id)
    return theirs < mine


def cacc_virtual(z: np.ndarray, ahead: Ahead | None, conflict: Conflict, target_speed_mps: float, own_id: int,
                 p: VehicleParams, c: CaccSection) -> np.ndarray:
    """The classical controller's virtual control (s'', d'') for belief mean z."""
    v = float(z[3])
    accel = c.cruise_gain * (target_speed_mps - v)
    if ahead is not None:
        accel = min(accel, spacing_accel(ahead.gap_m, ahead.closing_speed_mps, v, ahead.accel_mps2, c))
    if must_yield(conflict, own_id, c):
        # Stop with the front bumper a clearance before the crossing (half a lane and a car length).
        stop_gap = conflict.distance_m - p.length_m
        accel = min(accel, spacing_accel(stop_gap, v, v, 0.0, c))
    e, r = float(z[2]), float(z[4])
    d_dot = v * math.sin(e) + p.ref_offset_m * r * math.cos(e)
    lateral = -c.lateral_gain * float(z[1]) - c.lateral_damping * d_dot
    return np.array([accel, lateral])


def to_command(nu: np.ndarray, z: np.ndarray, p: VehicleParams, track: Track) -> np.ndarray:
    """Feedback linearization of nu at belief z: u = [v_cmd, kappa_cmd], saturated to the actuators."""
    kappa = float(track.curvature_at(z[0]))
    return np.asarray(command_from_virtual(np.asarray(nu, float), np.asarray(z, float), p, kappa), dtype=np.float64)


def wheel_angle(kappa_cmd: float, p: VehicleParams) -> float:
    """Front-wheel angle for a curvature command (bicycle geometry)."""
    return float(steering_angle(np.float64(kappa_cmd), p.wheelbase_m))
