"""Feature and control-law maths shared by the trainer's simulator and the car (array-module generic).

Every function here takes numpy arrays (the car) or torch tensors (the trainer, batched [E, N, ...])
through `shared.xp.ops_for`, and broadcasts over leading dimensions. The simulator builds the
observation of `shared.observation.LAYOUT` with these; the car's runtime must call the same ones so
that a policy sees the same features on both sides. Units are SI; frames as in `shared.model`.
"""

from __future__ import annotations

from typing import Any

from marlcc.shared.model import GRAVITY_MPS2
from marlcc.shared.xp import ops_for

UKF_SIGMA_ALPHA = 1.0
"""Merwe scaled sigma points used by both belief filters: filterpy MerweScaledSigmaPoints(5, 1.0, 2.0, 0.0)."""
UKF_SIGMA_BETA = 2.0
UKF_SIGMA_KAPPA = 0.0

LANE_KEEPING_NATURAL_FREQ_RADPS = 2.5
"""Lateral lane-keeping assist: d'' = -w^2 d - 2 zeta w d' (critically damped by default)."""
LANE_KEEPING_DAMPING = 1.0


def lane_keeping_accel(d: Any, d_dot: Any, natural_freq: float = LANE_KEEPING_NATURAL_FREQ_RADPS,
                       damping: float = LANE_KEEPING_DAMPING) -> Any:
    """Lateral virtual control d'' that brings the lateral offset d (m) back to the lane centre.

    The simulator adds it to the policy's d'' when lane-keeping assist is on (the default): the car must too.
    """
    return -natural_freq * natural_freq * d - 2.0 * damping * natural_freq * d_dot


def lateral_rate(e_psi: Any, v: Any, r: Any, ref_offset_m: Any) -> Any:
    """d' of the reference point in the track frame (shared.model Frenet equations)."""
    xp = ops_for(e_psi)
    return v * xp.sin(e_psi) + ref_offset_m * r * xp.cos(e_psi)


def body_velocity_world(heading: Any, v: Any, r: Any, ref_offset_m: Any) -> tuple[Any, Any]:
    """World velocity (vx, vy) of the reference point: v along the heading plus l*r to the left."""
    xp = ops_for(heading)
    c, s = xp.cos(heading), xp.sin(heading)
    return v * c - ref_offset_m * r * s, v * s + ref_offset_m * r * c


def to_body_frame(dx: Any, dy: Any, heading: Any) -> tuple[Any, Any]:
    """A world vector (dx, dy) in the body frame of a car with `heading` (x forward, y left)."""
    xp = ops_for(dx)
    c, s = xp.cos(heading), xp.sin(heading)
    return c * dx + s * dy, -s * dx + c * dy


def spacing_error(gap_m: Any, speed_mps: Any, standstill_m: float, time_headway_s: float) -> Any:
    """Gap minus the constant time-headway spacing policy standstill + h v (positive = too far)."""
    return gap_m - (standstill_m + time_headway_s * speed_mps)


def cacc_accel(gap_m: Any, speed_mps: Any, closing_speed_mps: Any, standstill_m: float, time_headway_s: float,
               kp: float = 0.6, kd: float = 1.8, leader_accel_mps2: Any = 0.0, kff: float = 0.0) -> Any:
    """Constant time-headway (C)ACC: a = kp e + kd e' (+ kff a_leader), e = gap - standstill - h v.

    e' is approximated by the relative speed (leader minus own = -closing speed) since h v' is the
    car's own acceleration, left to the controller. With h = 0.6 s, kp = 0.6, kd = 1.8 the
    predecessor-following loop satisfies the string-stability condition 2 kd h + kp h^2 >= 2 of the
    double integrator (gain of spacing error along the platoon <= 1).
    """
    return (kp * spacing_error(gap_m, speed_mps, standstill_m, time_headway_s)
            - kd * closing_speed_mps + kff * leader_accel_mps2)


def barrier_accel_limit(gap_m: Any, closing_speed_mps: Any, speed_mps: Any, ahead_present: Any, margin_m: float,
                        headway_s: float, rate_per_s: float, free_mps2: float = 1.0e3) -> Any:
    """The largest along-track acceleration that keeps the headway barrier h = gap - margin - T v >= 0
    forward invariant (a control barrier function: dh/dt = -closing - T a >= -rate h):

        a <= (rate h - closing) / T          (free_mps2 where no car is ahead)

    The learned policy's safety layer: it binds only close to the car ahead or when closing fast,
    and brakes harder the further the barrier is violated."""
    xp = ops_for(gap_m)
    h = gap_m - margin_m - headway_s * xp.maximum(speed_mps, 0.0)
    bound = (rate_per_s * h - closing_speed_mps) / headway_s
    return xp.where(ahead_present > 0.5, bound, 0.0 * bound + free_mps2)


def speed_barrier_accel_limit(speed_mps: Any, max_speed_mps: float, rate_per_s: float) -> Any:
    """The largest acceleration that keeps the speed barrier h = v_max - v >= 0 forward invariant
    (dh/dt = -a >= -rate h): a <= rate (v_max - v). It brakes a car above v_max back to it."""
    return rate_per_s * (max_speed_mps - speed_mps)


def lateral_barrier_bounds(d: Any, d_dot: Any, d_max_m: float, headway_s: float, rate_per_s: float
                           ) -> tuple[Any, Any]:
    """(lowest, highest) lateral acceleration d'' that keeps both lane barriers h = d_max -+ d - T d' >= 0
    forward invariant (dh/dt >= -rate h, as `barrier_accel_limit` along the track)."""
    upper = (rate_per_s * (d_max_m - d - headway_s * d_dot) - d_dot) / headway_s
    lower = -(rate_per_s * (d_max_m + d + headway_s * d_dot) + d_dot) / headway_s
    return lower, upper


def cruise_accel(speed_mps: Any, target_speed_mps: Any, gain_per_s: float = 1.0) -> Any:
    """Speed tracking without a car ahead: a = k (v_target - v)."""
    return gain_per_s * (target_speed_mps - speed_mps)


def idm_accel(gap_m: Any, speed_mps: Any, closing_speed_mps: Any, ahead_present: Any, desired_speed_mps: float,
              time_headway_s: float, standstill_m: float, max_accel_mps2: float, comfort_decel_mps2: float,
              exponent: float = 4.0) -> Any:
    """Intelligent Driver Model (Treiber, Hennecke, Helbing 2000); free road where no car is ahead."""
    xp = ops_for(gap_m)
    v = xp.maximum(speed_mps, 0.0)
    desired = standstill_m + xp.maximum(
        v * time_headway_s + v * closing_speed_mps / (2.0 * (max_accel_mps2 * comfort_decel_mps2) ** 0.5), 0.0)
    interaction = (desired / xp.maximum(gap_m, 1e-3)) ** 2
    interaction = xp.where(ahead_present > 0.5, interaction, 0.0 * interaction)
    return max_accel_mps2 * (1.0 - (v / desired_speed_mps) ** exponent - interaction)


def fcfs_must_yield(own_distance_m: Any, own_speed_mps: Any, other_distance_m: Any, other_speed_mps: Any,
                    other_present: Any, clearance_s: float, min_speed_mps: float = 0.05) -> Any:
    """First-come-first-served crossing: 1 where the other car reaches the conflict point first.

    Arrival times are distance / speed (a car already inside the conflict zone, distance <= 0, has
    arrived); the ego yields when the other arrives earlier, or within `clearance_s` after it while
    the other is the closer one.
    """
    xp = ops_for(own_distance_m)
    t_own = xp.maximum(own_distance_m, 0.0) / xp.maximum(own_speed_mps, min_speed_mps)
    t_other = xp.maximum(other_distance_m, 0.0) / xp.maximum(other_speed_mps, min_speed_mps)
    first = (t_other < t_own) | ((xp.abs(t_other - t_own) < clearance_s) & (other_distance_m < own_distance_m))
    return xp.where(other_present > 0.5, xp.where(first, 1.0 + 0.0 * t_own, 0.0 * t_own), 0.0 * t_own)


def fuel_rate(speed_mps: Any, accel_mps2: Any, speed_ref_mps: float) -> Any:
    """Normalized fuel/energy rate rho(v, a) of a power-based model (rolling + aero + inertia).

    rho = (c_r v + c_a v^3 + max(a, 0) v / g) / (c_r v_ref + c_a v_ref^3), so rho = 1 cruising at v_ref.
    Coefficients (c_r = 0.015, c_a = 0.3 / v_ref^2) make rolling and aero losses comparable at v_ref.
    """
    xp = ops_for(speed_mps)
    v = xp.maximum(speed_mps, 0.0)
    c_roll, c_aero = 0.015, 0.3 * 0.015 / (speed_ref_mps * speed_ref_mps)
    power = c_roll * v + c_aero * v * v * v + xp.maximum(accel_mps2, 0.0) * v / GRAVITY_MPS2
    return power / (c_roll * speed_ref_mps + c_aero * speed_ref_mps ** 3)


def safety_penalty(gap_m: Any, speed_mps: Any, ahead_present: Any, standstill_m: float,
                   min_time_headway_s: float) -> Any:
    """J_safe headway term: (1 - gap / (standstill + h_min v))^2 where the gap is below that, else 0."""
    xp = ops_for(gap_m)
    safe_gap = standstill_m + min_time_headway_s * xp.maximum(speed_mps, 0.0)
    shortfall = xp.maximum(1.0 - gap_m / safe_gap, 0.0)
    return xp.where(ahead_present > 0.5, shortfall * shortfall, 0.0 * shortfall)


def proximity_penalty(distance_m: Any, safe_distance_m: float) -> Any:
    """J_safe proximity term to a car on a crossing path: (1 - dist / safe)^2 inside `safe_distance_m`."""
    shortfall = ops_for(distance_m).maximum(1.0 - distance_m / safe_distance_m, 0.0)
    return shortfall * shortfall
