"""Process and measurement models of the belief filter (`shared.ukf`), run by the car (numpy) and the trainer
(torch, batched): one definition of what a belief means.

Belief state z = [s, d, e_psi, v, r] in the track frame of the car's path (shared.model).
- Prediction: the shared vehicle model in the track frame, driven by the command last applied.
- IMU: body acceleration at the reference point and yaw rate (`hx_imu`).
- Ultrasonic: ranges to the lane walls ray-cast from the believed pose (`hx_ranges`).
- The car ahead: the front gap predicted from the neighbour's own (age-compensated) belief (`hx_gap`).
  The filter uses it only to tell that its front beam sees that car (the beam is then left out: the own
  pose comes from the own sensors), on the car and in the trainer alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from marlcc.shared import sensors
from marlcc.shared.model import VehicleParams, frenet_derivative, rk4_step
from marlcc.shared.track import TrackArrays, curvature_at, to_world, wrap_s
from marlcc.shared.xp import ops_for, wrap_angle

HEADING_INDEX = 2
"""Index of the angle in z: residuals and means of it wrap."""
AMBIGUOUS_RANGE_STD_M = 0.15
"""A range beam whose predicted range spreads more than this over the sigma points is not used (it grazes an edge
or an opening: `shared.ukf.update`'s max_spread), on the car and in the trainer."""


@dataclass(frozen=True)
class NoiseModel:
    """Filter noise, 1-sigma. Process noise is per sqrt(second) (a white-noise rate)."""

    process_std: tuple[float, float, float, float, float] = (0.02, 0.02, 0.05, 0.3, 0.3)
    imu_accel_std_mps2: float = 0.3
    """Larger than the sensor noise: it also covers vibration and the unmodelled lag mismatch."""
    imu_gyro_std_radps: float = 0.02
    range_std_m: float = 0.03
    gap_std_m: float = 0.05

    def process_cov(self, dt: float) -> np.ndarray:
        return np.diag(np.square(self.process_std)) * dt


NOISE = NoiseModel()


def fx(z: Any, dt: float, u: Any, p: VehicleParams, track: TrackArrays) -> Any:
    """Predict the belief state dt ahead under command u (RK4 of the Frenet model); angles wrapped."""
    xp = ops_for(z)

    def derivative(state: Any) -> Any:
        return frenet_derivative(state, u, p, curvature_at(track, state[..., 0]))

    out = rk4_step(derivative, z, dt)
    return xp.stack(
        [wrap_s(track, out[..., 0]), out[..., 1], wrap_angle(out[..., 2]), out[..., 3], out[..., 4]], axis=-1
    )


def hx_imu(z: Any, u: Any, p: VehicleParams) -> Any:
    """[a_x, a_y, yaw rate] an IMU at the reference point reads (body frame, gravity removed)."""
    xp = ops_for(z)
    v, r = z[..., 3], z[..., 4]
    ell = p.ref_offset_m
    v_dot = (u[..., 0] - v) / p.tau_speed_s
    r_dot = (v * u[..., 1] - r) / p.tau_yaw_s
    return xp.stack([v_dot - ell * r * r, v * r + ell * r_dot, r], axis=-1)


def world_pose(z: Any, track: TrackArrays) -> tuple[Any, Any, Any]:
    """World (x, y, heading) of a belief state."""
    x, y, centre_heading = to_world(track, z[..., 0], z[..., 1])
    return x, y, centre_heading + z[..., 2]


def hx_ranges(
    z: Any,
    track: TrackArrays,
    walls: tuple[Any, Any, Any, Any],
    mounts: tuple[sensors.Mount, ...] = sensors.MOUNTS,
    rays_per_beam: int = 1,
) -> Any:
    """Expected ultrasonic ranges [..., B] to the walls from the believed pose."""
    x, y, heading = world_pose(z, track)
    ox, oy, ang = sensors.beam_origins(x, y, heading, mounts)
    return sensors.cast_ranges(ox, oy, ang, walls, rays_per_beam)


def hx_gap(z: Any, ahead_s: Any, length_m: float, lap_m: float | None = None) -> Any:
    """Bumper-to-bumper gap to a car ahead on the same path at along-track position ahead_s."""
    gap = ahead_s - z[..., 0] - length_m
    if lap_m is not None:
        gap = gap - lap_m * ops_for(gap).floor(gap / lap_m)
    return gap


def age_compensate(mean: Any, age_s: Any, accel_along_mps2: Any = 0.0) -> Any:
    """A neighbour's belief mean carried forward by its message age (constant along-track acceleration)."""
    xp = ops_for(mean)
    v = mean[..., 3]
    return xp.stack(
        [
            mean[..., 0] + v * age_s + 0.5 * accel_along_mps2 * age_s * age_s,
            mean[..., 1],
            mean[..., 2],
            v + accel_along_mps2 * age_s,
            mean[..., 4],
        ],
        axis=-1,
    )


def age_inflation_var(age_s: Any, noise: NoiseModel = NOISE) -> Any:
    """Variances [..., 5] added to an age-compensated belief of age [...] (process noise over the age): the
    trainer's neighbour view (batched) and the car's fusion (`age_inflation`) both use this."""
    return ops_for(age_s).stack([age_s * (std * std) for std in noise.process_std], axis=-1)


def age_inflation(age_s: float, noise: NoiseModel = NOISE) -> np.ndarray:
    """Covariance [5, 5] added to an age-compensated belief (`age_inflation_var` on the diagonal)."""
    return np.diag(age_inflation_var(np.float64(max(0.0, float(age_s))), noise))


KNOWN_CARS = 4
"""Known cars (the nearest, from their own beliefs) whose footprints join the walls in the range model."""
_FAR_M = 1.0e4
_NO_CAR = 1.0e18


def known_car_segments(x: Any, y: Any, other_x: Any, other_y: Any, other_heading: Any, valid: Any, k: int,
                       length_m: float, width_m: float) -> tuple[Any, Any, Any, Any]:
    """Footprint edges [..., 4k] of the k known cars nearest to (x, y) [...], from the others' world poses
    [..., M] where `valid` [..., M]; slots without a car are placed far away (no ray reaches them).

    The range model sees these cars as it sees the walls: a side beam that hits a neighbour queued beside the
    car is explained instead of pulling the belief (without them, stopped cars at the testbed's crossing lost
    their pose: along-track error 38 cm RMS against 1.6 cm). The front beam on the car ahead is not used at all
    (module docstring)."""
    xp = ops_for(other_x)
    dist = xp.where(valid, (other_x - x[..., None]) ** 2 + (other_y - y[..., None]) ** 2,
                    xp.full_like(other_x, _NO_CAR))
    d, idx = xp.smallest_k(dist, k)
    far = d >= _NO_CAR
    ox, oy, oh = (xp.where(far, xp.full_like(d, _FAR_M), xp.take(t, idx)) for t in (other_x, other_y, other_heading))
    edges = sensors.box_edges(ox, oy, oh, length_m, width_m)
    return tuple(e.reshape(*e.shape[:-2], -1) for e in edges)


def wall_segments(walls: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split a track's [M, 4] wall array into the (x1, y1, x2, y2) tuple the ray cast takes."""
    return walls[:, 0], walls[:, 1], walls[:, 2], walls[:, 3]
