"""Feedback linearization of the vehicle model (MARL-CC's geometric action space).

Flat outputs y = (s, d): the reference point's along-track and lateral position in the track
frame. Both have relative degree two with u = [v_cmd, kappa_cmd] (see `shared.model`), so

    y'' = alpha(z) + beta(z) u,       u = beta(z)^-1 (nu - alpha(z))

where nu = (s'', d'') is the virtual control the policy outputs. With the acceleration of the
reference point written in the body axes (a_t along the heading, a_n to the left),

    a_t = -v/tau_v - l r^2          + v_cmd / tau_v
    a_n =  v r - l r/tau_r          + l v kappa_cmd / tau_r

and the track-frame kinematics of a point on a piecewise-constant-curvature centreline,

    s'' = (a_T + 2 kappa s' d') / (1 - kappa d),     d'' = a_N - kappa (1 - kappa d) s'^2,

with (a_T, a_N) = the body acceleration rotated by the heading error e_psi. det beta =
l v / (tau_v tau_r (1 - kappa d)): the lateral channel is singular at v = 0 (steering does
nothing to a car at rest). There the speed is floored at `v_floor` (the command stays finite and
is then saturated by the actuator limits) and the sample is flagged singular.
"""

from __future__ import annotations

from typing import Any

from marlcc.shared.model import VehicleParams, limit_command
from marlcc.shared.xp import ops_for

DEFAULT_V_FLOOR_MPS = 0.05
"""Below this speed the lateral channel is treated as singular (see module docstring)."""


def _track_rates(z: Any, p: VehicleParams, kappa: Any) -> tuple[Any, Any, Any]:
    """(s', d', 1 - kappa d) for z = [s, d, e, v, r]."""
    xp = ops_for(z)
    d, e, v, r = z[..., 1], z[..., 2], z[..., 3], z[..., 4]
    ell = p.ref_offset_m
    c, s = xp.cos(e), xp.sin(e)
    one_minus = 1.0 - kappa * d
    s_dot = (v * c - ell * r * s) / one_minus
    d_dot = v * s + ell * r * c
    return s_dot, d_dot, one_minus


def alpha_beta(z: Any, p: VehicleParams, kappa: Any) -> tuple[Any, Any]:
    """alpha(z) [..., 2] and beta(z) [..., 2, 2] with y'' = alpha + beta u (Lie derivatives L_f^2 h, L_g L_f h)."""
    xp = ops_for(z)
    e, v, r = z[..., 2], z[..., 3], z[..., 4]
    ell = p.ref_offset_m
    c, s = xp.cos(e), xp.sin(e)
    s_dot, d_dot, one_minus = _track_rates(z, p, kappa)
    alpha_t = -v / p.tau_speed_s - ell * r * r
    alpha_n = v * r - ell * r / p.tau_yaw_s
    alpha_s = (alpha_t * c - alpha_n * s + 2.0 * kappa * s_dot * d_dot) / one_minus
    alpha_d = alpha_t * s + alpha_n * c - kappa * one_minus * s_dot * s_dot
    gain_v = 1.0 / p.tau_speed_s + 0.0 * v
    gain_k = ell * v / p.tau_yaw_s
    beta = xp.stack(
        [
            xp.stack([gain_v * c / one_minus, -gain_k * s / one_minus], axis=-1),
            xp.stack([gain_v * s, gain_k * c], axis=-1),
        ],
        axis=-2,
    )
    return xp.stack([alpha_s, alpha_d], axis=-1), beta


def virtual_to_command(
    nu: Any, z: Any, p: VehicleParams, kappa: Any, v_floor: float = DEFAULT_V_FLOOR_MPS
) -> tuple[Any, Any]:
    """u = beta(z)^-1 (nu - alpha(z)) before actuator limits, and the singular-region mask.

    Solved in closed form: track-frame acceleration -> body axes -> the two decoupled gains.
    """
    xp = ops_for(z)
    e, v, r = z[..., 2], z[..., 3], z[..., 4]
    ell = p.ref_offset_m
    c, s = xp.cos(e), xp.sin(e)
    s_dot, d_dot, one_minus = _track_rates(z, p, kappa)
    accel_track_t = nu[..., 0] * one_minus - 2.0 * kappa * s_dot * d_dot
    accel_track_n = nu[..., 1] + kappa * one_minus * s_dot * s_dot
    accel_t = accel_track_t * c + accel_track_n * s
    accel_n = -accel_track_t * s + accel_track_n * c
    v_cmd = v + p.tau_speed_s * (accel_t + ell * r * r)
    singular = xp.abs(v) < v_floor
    v_safe = xp.where(singular, v_floor + 0.0 * v, v)
    kappa_cmd = (p.tau_yaw_s * (accel_n - v * r) + ell * r) / (ell * v_safe)
    return xp.stack([v_cmd, kappa_cmd], axis=-1), singular


def command_from_virtual(
    nu: Any, z: Any, p: VehicleParams, kappa: Any, v_floor: float = DEFAULT_V_FLOOR_MPS
) -> Any:
    """The actuator command for virtual control nu: linearize, then saturate (`limit_command`)."""
    u, _ = virtual_to_command(nu, z, p, kappa, v_floor)
    return limit_command(u, z[..., 3], p)


def output_acceleration(z: Any, u: Any, p: VehicleParams, kappa: Any) -> Any:
    """y'' = alpha(z) + beta(z) u: the (s'', d'') that command u produces."""
    alpha, beta = alpha_beta(z, p, kappa)
    return alpha + (beta @ u[..., None])[..., 0]
