"""From a decision to actuator commands.

Both controllers speak the virtual control nu = (s'', d'') of the flat outputs (shared.linearization).
The learned policy outputs it directly; the lane-keeping assist the trainer adds to its d'' by
default (`shared.features.lane_keeping_accel`) is added here too (`policy.lane_keeping_assist`).
The classical controller is the trainer's baseline, the one implementation in `shared.controllers`
(CACC spacing policy, first-come-first-served crossing, lane keeping), here with batch 1 on the car's
own estimates and the `[cacc]` parameters (`shared.params.ControlParams`, the trainer's values).

`to_command` turns nu into u = [v_cmd, kappa_cmd] by feedback linearization (with actuator
saturation), and `wheel_angle` into the servo's angle.
"""

from __future__ import annotations

import numpy as np

from marlcc.shared import controllers as shared_controllers
from marlcc.shared.linearization import command_from_virtual
from marlcc.shared.model import VehicleParams, steering_angle
from marlcc.shared.params import ControlParams
from marlcc.shared.track import Track
from marlcc.vehicle.features import Ahead, Conflict


def lane_keeping(z: np.ndarray, p: VehicleParams, c: ControlParams) -> float:
    """Lateral virtual control d'' back to the lane centre for belief mean z (`shared.controllers.lane_keeping`)."""
    return float(shared_controllers.lane_keeping(np.asarray(z, float)[None], p.ref_offset_m, c)[0])


def leader_terms(speed: float, ahead: Ahead, conflict: Conflict, c: ControlParams) -> tuple[float, float, bool]:
    """(gap, closing speed, present) to follow: the car ahead, or the FCFS stop point when yielding."""
    gap, closing, present = shared_controllers.fcfs_terms(
        np.array([speed]), np.array([ahead.gap_m]), np.array([ahead.closing_speed_mps]), np.array([ahead.present]),
        np.array([conflict.distance_m]), np.array([conflict.other_distance_m]), np.array([conflict.other_speed_mps]),
        np.array([conflict.other_present]), c)
    return float(gap[0]), float(closing[0]), bool(present[0])


def cacc_virtual(z: np.ndarray, ahead: Ahead, conflict: Conflict, target_speed_mps: float, p: VehicleParams,
                 c: ControlParams) -> np.ndarray:
    """The classical controller's virtual control (s'', d'') for belief mean z (`shared.controllers`)."""
    speed = float(z[3])
    gap, closing, present = leader_terms(speed, ahead, conflict, c)
    along = shared_controllers.cacc_along(np.array([speed]), np.array([gap]), np.array([closing]),
                                          np.array([present]), target_speed_mps, c, ahead.accel_mps2)
    return np.array([float(along[0]), lane_keeping(z, p, c)])


def to_command(nu: np.ndarray, z: np.ndarray, p: VehicleParams, track: Track) -> np.ndarray:
    """Feedback linearization of nu at belief z: u = [v_cmd, kappa_cmd], saturated to the actuators."""
    kappa = float(track.curvature_at(z[0]))
    return np.asarray(command_from_virtual(np.asarray(nu, float), np.asarray(z, float), p, kappa), dtype=np.float64)


def wheel_angle(kappa_cmd: float, p: VehicleParams) -> float:
    """Front-wheel angle for a curvature command (bicycle geometry)."""
    return float(steering_angle(np.float64(kappa_cmd), p.wheelbase_m))
