"""The vehicle model, written once against an array module (numpy on the car, torch in the trainer).

Kinematic bicycle about a reference point `ref_offset_m` ahead of the rear axle (the car's
centre by default), with first-order actuator lag on both channels. Control-affine:

    x = [px, py, psi, v, r]      position of the reference point (m), heading (rad), speed (m/s), yaw rate (rad/s)
    u = [v_cmd, kappa_cmd]       speed set-point of the ESC (m/s), path-curvature command of the steering (1/m)

    px'  = v cos(psi) - l r sin(psi)
    py'  = v sin(psi) + l r cos(psi)
    psi' = r
    v'   = (v_cmd - v) / tau_v                  ESC/motor lag
    r'   = (v kappa_cmd - r) / tau_r            steering servo + tyre lag (kinematic yaw rate v*kappa)

so f(x) = [v c - l r s, v s + l r c, r, -v/tau_v, -r/tau_r] and g(x) = [[0,0],[0,0],[0,0],[1/tau_v,0],[0,v/tau_r]].
The same model in the track (Frenet) frame of a centreline with curvature kappa(s):

    z = [s, d, e_psi, v, r]      along-track position, lateral offset (left +), heading error
    s'     = (v cos e - l r sin e) / (1 - kappa d)
    d'     = v sin e + l r cos e
    e_psi' = r - kappa s'

Friction, motor and steering limits act as actuator saturation (`limit_command`), keeping f, g affine.
Steering angle and curvature are tied by the bicycle geometry: kappa = tan(delta) / wheelbase.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from marlcc.shared.xp import ops_for

GRAVITY_MPS2 = 9.81

STATE_NAMES = ("px", "py", "psi", "v", "r")
FRENET_STATE_NAMES = ("s", "d", "e_psi", "v", "r")
CONTROL_NAMES = ("v_cmd", "kappa_cmd")
STATE_DIM = len(STATE_NAMES)
CONTROL_DIM = len(CONTROL_NAMES)


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters. Fields may be floats or arrays broadcastable to the batch (randomized fleets)."""

    wheelbase_m: float
    """Distance between the axles."""
    ref_offset_m: float
    """Distance of the reference point (state position) ahead of the rear axle."""
    length_m: float
    """Body length, for footprints and gaps."""
    width_m: float
    """Body width, for footprints."""
    tau_speed_s: float
    """First-order lag of the speed channel (ESC and motor)."""
    tau_yaw_s: float
    """First-order lag of the yaw rate behind the kinematic yaw rate v*kappa (servo and tyres)."""
    max_speed_mps: float
    """Largest speed set-point the ESC accepts."""
    max_accel_mps2: float
    """Motor/brake acceleration limit, before friction."""
    max_steer_rad: float
    """Steering servo end stop."""
    friction_mu: float
    """Tyre-road friction coefficient; bounds longitudinal and lateral acceleration by mu*g."""

    def replace(self, **changes: Any) -> VehicleParams:
        return replace(self, **changes)


TOY_CAR = VehicleParams(
    wheelbase_m=0.26,
    ref_offset_m=0.13,
    length_m=0.40,
    width_m=0.20,
    tau_speed_s=0.25,
    tau_yaw_s=0.08,
    max_speed_mps=2.5,
    max_accel_mps2=3.0,
    max_steer_rad=0.45,
    friction_mu=0.8,
)
"""A 1:10 toy car (the testbed and the HIL fleet)."""

FULL_SIZE_CAR = VehicleParams(
    wheelbase_m=2.7,
    ref_offset_m=1.35,
    length_m=4.5,
    width_m=1.8,
    tau_speed_s=0.6,
    tau_yaw_s=0.15,
    max_speed_mps=40.0,
    max_accel_mps2=3.5,
    max_steer_rad=0.55,
    friction_mu=0.9,
)
"""A passenger car (ring, intersection, merge)."""


@dataclass(frozen=True)
class Randomization:
    """Ranges of domain randomization, as relative spreads around the nominal parameters."""

    friction_rel: float = 0.2
    """friction_mu scaled by U(1 - x, 1 + x)."""
    lag_rel: float = 0.3
    """tau_speed_s and tau_yaw_s scaled by U(1 - x, 1 + x)."""
    wheelbase_rel: float = 0.05
    """wheelbase_m scaled by U(1 - x, 1 + x): the controller keeps the nominal one (wheelbase error)."""


def randomize(
    params: VehicleParams, rng: np.random.Generator, shape: tuple[int, ...], spread: Randomization
) -> VehicleParams:
    """Per-car parameters drawn around `params`; fields become float64 arrays of `shape`."""

    def scaled(value: float, rel: float) -> np.ndarray:
        return value * rng.uniform(1.0 - rel, 1.0 + rel, size=shape)

    wheelbase = scaled(params.wheelbase_m, spread.wheelbase_rel)
    out = {f.name: np.full(shape, getattr(params, f.name), dtype=np.float64) for f in fields(params)}
    out.update(
        friction_mu=scaled(params.friction_mu, spread.friction_rel),
        tau_speed_s=scaled(params.tau_speed_s, spread.lag_rel),
        tau_yaw_s=scaled(params.tau_yaw_s, spread.lag_rel),
        wheelbase_m=wheelbase,
        ref_offset_m=wheelbase * (params.ref_offset_m / params.wheelbase_m),
    )
    return VehicleParams(**out)


def drift(x: Any, p: VehicleParams) -> Any:
    """f(x), shape [..., 5]."""
    xp = ops_for(x)
    psi, v, r = x[..., 2], x[..., 3], x[..., 4]
    c, s = xp.cos(psi), xp.sin(psi)
    ell = p.ref_offset_m
    return xp.stack([v * c - ell * r * s, v * s + ell * r * c, r, -v / p.tau_speed_s, -r / p.tau_yaw_s], axis=-1)


def input_matrix(x: Any, p: VehicleParams) -> Any:
    """g(x), shape [..., 5, 2]."""
    xp = ops_for(x)
    v = x[..., 3]
    zero = xp.zeros_like(v)
    col_v = xp.stack([zero, zero, zero, zero * 0 + 1.0 / p.tau_speed_s, zero], axis=-1)
    col_k = xp.stack([zero, zero, zero, zero, v / p.tau_yaw_s], axis=-1)
    return xp.stack([col_v, col_k], axis=-1)


def world_derivative(x: Any, u: Any, p: VehicleParams) -> Any:
    """x' = f(x) + g(x) u, evaluated without forming g (the hot path)."""
    xp = ops_for(x)
    psi, v, r = x[..., 2], x[..., 3], x[..., 4]
    v_cmd, kappa_cmd = u[..., 0], u[..., 1]
    c, s = xp.cos(psi), xp.sin(psi)
    ell = p.ref_offset_m
    return xp.stack(
        [
            v * c - ell * r * s,
            v * s + ell * r * c,
            r,
            (v_cmd - v) / p.tau_speed_s,
            (v * kappa_cmd - r) / p.tau_yaw_s,
        ],
        axis=-1,
    )


def frenet_derivative(z: Any, u: Any, p: VehicleParams, kappa: Any) -> Any:
    """z' for z = [s, d, e_psi, v, r] on a centreline of curvature `kappa` (evaluated at z's s)."""
    xp = ops_for(z)
    d, e, v, r = z[..., 1], z[..., 2], z[..., 3], z[..., 4]
    v_cmd, kappa_cmd = u[..., 0], u[..., 1]
    ell = p.ref_offset_m
    c, s = xp.cos(e), xp.sin(e)
    s_dot = (v * c - ell * r * s) / (1.0 - kappa * d)
    return xp.stack(
        [
            s_dot,
            v * s + ell * r * c,
            r - kappa * s_dot,
            (v_cmd - v) / p.tau_speed_s,
            (v * kappa_cmd - r) / p.tau_yaw_s,
        ],
        axis=-1,
    )


def rk4_step(derivative: Callable[[Any], Any], x: Any, dt: float) -> Any:
    """One classical Runge-Kutta step of x' = derivative(x)."""
    k1 = derivative(x)
    k2 = derivative(x + 0.5 * dt * k1)
    k3 = derivative(x + 0.5 * dt * k2)
    k4 = derivative(x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def step_world(x: Any, u: Any, p: VehicleParams, dt: float) -> Any:
    """Advance the world-frame model by dt with the command held (zero-order hold)."""
    return rk4_step(lambda state: world_derivative(state, u, p), x, dt)


def max_curvature(v: Any, p: VehicleParams) -> Any:
    """Largest |kappa| the car can follow: steering end stop and lateral friction mu*g >= v^2 kappa."""
    xp = ops_for(v)
    steer = p.max_steer_rad
    steer_limit = math.tan(steer) if isinstance(steer, int | float) else ops_for(steer).tan(steer)
    geometric = steer_limit / p.wheelbase_m
    friction = p.friction_mu * GRAVITY_MPS2 / xp.maximum(v * v, 1e-6)
    return xp.minimum(geometric + 0.0 * v, friction)


def limit_command(u: Any, v: Any, p: VehicleParams) -> Any:
    """Saturate u = [v_cmd, kappa_cmd] to what the actuators and the road allow at speed v.

    The speed set-point is kept in [0, max_speed] (no reverse) and within the acceleration the
    lag can produce without exceeding min(max_accel, mu*g); curvature within `max_curvature`.
    """
    xp = ops_for(u)
    accel = xp.minimum(p.max_accel_mps2 + 0.0 * v, p.friction_mu * GRAVITY_MPS2 + 0.0 * v)
    dv = accel * p.tau_speed_s
    v_cmd = xp.clip(u[..., 0], v - dv, v + dv)
    v_cmd = xp.clip(v_cmd, 0.0 * v, p.max_speed_mps + 0.0 * v)
    k_max = max_curvature(v, p)
    kappa = xp.clip(u[..., 1], -k_max, k_max)
    return xp.stack([v_cmd, kappa], axis=-1)


def steering_angle(kappa: Any, wheelbase_m: float) -> Any:
    """Front-wheel angle that produces path curvature kappa (bicycle geometry)."""
    return ops_for(kappa).arctan(kappa * wheelbase_m)


def curvature_from_steering(delta: Any, wheelbase_m: float) -> Any:
    """Path curvature produced by front-wheel angle delta."""
    return ops_for(delta).tan(delta) / wheelbase_m
