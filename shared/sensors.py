"""Sensor contract shared by the trainer's simulator, the HIL emulator and the car's estimator:
where the ultrasonic range finders sit, their limits and rates, the IMU's rates and noise, and
the ray cast that turns a pose into ranges (written against the array module).

Ultrasonic parts are DFRobot A02YYUW-class (UART, 30-4500 mm, ~10 Hz, ~60 degree cone); the IMU is
WitMotion-class (acceleration, angular rate, angles at 100 Hz). See `vehicle/drivers/`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from marlcc.shared.xp import ops_for

ULTRASONIC_MIN_M = 0.03
ULTRASONIC_MAX_M = 4.5
ULTRASONIC_RATE_HZ = 10.0
ULTRASONIC_NOISE_M = 0.01
"""1-sigma range noise used by the simulators and the estimator's R."""
ULTRASONIC_BEAM_HALF_ANGLE_RAD = math.radians(8.0)
"""Half-width of the effective cone (the rays the simulators cast: centre and both edges)."""
IMU_RATE_HZ = 100.0
IMU_ACCEL_NOISE_MPS2 = 0.05
IMU_GYRO_NOISE_RADPS = 0.005
IMU_GYRO_BIAS_RADPS = 0.003
"""Typical 1-sigma turn-on gyro bias (the simulators draw one per car)."""


@dataclass(frozen=True)
class Mount:
    name: str
    x_m: float
    """Ahead of the car's reference point (body frame)."""
    y_m: float
    """Left of the reference point."""
    yaw_rad: float
    """Beam direction relative to the body x axis."""


def toy_mounts(length_m: float = 0.40, width_m: float = 0.20) -> tuple[Mount, ...]:
    """The five range finders of the toy car, at the bumper and the sides."""
    hl, hw = 0.5 * length_m, 0.5 * width_m
    return (
        Mount("front", hl, 0.0, 0.0),
        Mount("front_left", hl, 0.6 * hw, math.radians(40.0)),
        Mount("front_right", hl, -0.6 * hw, math.radians(-40.0)),
        Mount("left", 0.0, hw, math.radians(90.0)),
        Mount("right", 0.0, -hw, math.radians(-90.0)),
    )


MOUNTS = toy_mounts()
MOUNT_NAMES = tuple(m.name for m in MOUNTS)


def ray_segment_distance(ox: Any, oy: Any, dx: Any, dy: Any, x1: Any, y1: Any, x2: Any, y2: Any, far: float) -> Any:
    """Distance along the ray (o, unit direction d) to segments (x1,y1)-(x2,y2); `far` where it misses.

    All arguments broadcast: e.g. rays [..., B, 1] against segments [M].
    """
    xp = ops_for(ox)
    ex, ey = x2 - x1, y2 - y1
    denom = dx * ey - dy * ex
    wx, wy = x1 - ox, y1 - oy
    denom_ok = xp.abs(denom) > 1e-12
    denom_safe = xp.where(denom_ok, denom, xp.ones_like(denom))
    t = (wx * ey - wy * ex) / denom_safe  # along the ray
    u = (wx * dy - wy * dx) / denom_safe  # along the segment
    hit = denom_ok & (t > 0.0) & (u >= 0.0) & (u <= 1.0)
    return xp.where(hit, t, far + 0.0 * t)


def box_edges(x: Any, y: Any, heading: Any, length_m: Any, width_m: Any) -> tuple[Any, Any, Any, Any]:
    """The four edges of each car's footprint as segment endpoint arrays [..., 4] (x1, y1, x2, y2)."""
    xp = ops_for(x)
    c, s = xp.cos(heading), xp.sin(heading)
    hl, hw = 0.5 * length_m, 0.5 * width_m
    corners_x = [x + c * a - s * b for a, b in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]
    corners_y = [y + s * a + c * b for a, b in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]
    x1 = xp.stack(corners_x, axis=-1)
    y1 = xp.stack(corners_y, axis=-1)
    x2 = xp.stack(corners_x[1:] + corners_x[:1], axis=-1)
    y2 = xp.stack(corners_y[1:] + corners_y[:1], axis=-1)
    return x1, y1, x2, y2


def beam_origins(x: Any, y: Any, heading: Any, mounts: tuple[Mount, ...] = MOUNTS) -> tuple[Any, Any, Any]:
    """World origin and direction angle of every beam, [..., B]."""
    xp = ops_for(x)
    c, s = xp.cos(heading), xp.sin(heading)
    ox = xp.stack([x + c * m.x_m - s * m.y_m for m in mounts], axis=-1)
    oy = xp.stack([y + s * m.x_m + c * m.y_m for m in mounts], axis=-1)
    ang = xp.stack([heading + m.yaw_rad for m in mounts], axis=-1)
    return ox, oy, ang


def ray_offsets(rays_per_beam: int, half_angle_rad: float = ULTRASONIC_BEAM_HALF_ANGLE_RAD) -> list[float]:
    """Angular offsets of the rays a beam is cast as: evenly across its cone, edges included."""
    if rays_per_beam == 1:
        return [0.0]
    return [half_angle_rad * (2.0 * i / (rays_per_beam - 1) - 1.0) for i in range(rays_per_beam)]


def cast_ranges(ox: Any, oy: Any, angle: Any, segments: tuple[Any, Any, Any, Any], rays_per_beam: int = 3,
                half_angle_rad: float = ULTRASONIC_BEAM_HALF_ANGLE_RAD, per_beam: bool = False) -> Any:
    """Nearest hit of each beam [..., B] against segments (x1, y1, x2, y2), each of shape [..., M] or [M]
    (with per_beam, [..., B, M]: each beam its own candidates).

    A beam is `rays_per_beam` rays across its cone (half-width `half_angle_rad`); it reads the nearest. Misses
    read ULTRASONIC_MAX_M, and anything beyond the sensor's range as well; nothing reads closer than
    ULTRASONIC_MIN_M.
    """
    xp = ops_for(ox)
    x1, y1, x2, y2 = segments if per_beam else (seg[..., None, :] for seg in segments)  # [..., 1 or B, M]
    best = None
    for off in ray_offsets(rays_per_beam, half_angle_rad):
        a = angle + off
        dist = ray_segment_distance(ox[..., None], oy[..., None], xp.cos(a)[..., None], xp.sin(a)[..., None],
                                    x1, y1, x2, y2, ULTRASONIC_MAX_M)
        nearest = xp.amin(dist, axis=-1)
        best = nearest if best is None else xp.minimum(best, nearest)
    return xp.clip(best, ULTRASONIC_MIN_M, ULTRASONIC_MAX_M)
