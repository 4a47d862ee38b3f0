"""The classical controllers, written once: CACC spacing policy + lane keeping + first-come-first-served crossing.

Array-module generic (`shared.xp`) over leading batch dimensions: the trainer runs them batched on
torch tensors decoded from observations (`trainer/sim/controllers.py`), the car with batch 1 on its own
estimates (`vehicle/control.py`). Every parameter comes from one `shared.params.ControlParams`.

- CACC: constant time-headway spacing (`features.cacc_accel`), limited by the cruise law
  (`features.cruise_accel`), clamped to `max_accel_mps2`;
- FCFS (`features.fcfs_must_yield`): a car that must yield treats a stop point `stop_margin_m` before
  the conflict point as a standing car ahead;
- lateral: the lane-keeping law (`features.lane_keeping_accel`), also the policy's lane-keeping assist.
"""

from __future__ import annotations

from typing import Any

from marlcc.shared import features
from marlcc.shared.observation import LAYOUT, MAX_CONFLICT_DISTANCE_M, MAX_SENSED_RANGE_M
from marlcc.shared.params import ControlParams
from marlcc.shared.xp import ops_for


def fcfs_terms(speed: Any, gap: Any, closing: Any, present: Any, conflict_m: Any, other_m: Any, other_speed: Any,
               other_present: Any, p: ControlParams) -> tuple[Any, Any, Any]:
    """The (gap, closing speed, present bool) a controller follows: the car ahead, or the FCFS stop point."""
    if not p.fcfs:
        return gap, closing, present
    xp = ops_for(speed)
    must = features.fcfs_must_yield(conflict_m, speed, other_m, other_speed, xp.to_float(other_present),
                                    p.clearance_s) > 0.5
    must = must & (conflict_m > 0.0)
    stop_gap = xp.maximum(conflict_m - p.stop_margin_m, 0.01)
    use_stop = must & (~present | (stop_gap < gap))
    return xp.where(use_stop, stop_gap, gap), xp.where(use_stop, speed, closing), present | use_stop


def leader_terms(obs: Any, p: ControlParams) -> tuple[Any, Any, Any, Any]:
    """(speed, gap, closing speed, present bool) of what a controller follows, decoded from observations [..., O]."""
    def get(name: str) -> Any:
        return LAYOUT.decode(obs, name)

    speed, other = get("own_speed"), get("conflict_other_distance")
    gap, closing, present = fcfs_terms(speed, get("ahead_gap"), get("ahead_closing_speed"), get("ahead_present") > 0.5,
                                       get("conflict_distance"), other, get("conflict_other_speed"),
                                       other < MAX_CONFLICT_DISTANCE_M - 1e-3, p)
    return speed, gap, closing, present


def cacc_along(speed: Any, gap: Any, closing: Any, present: Any, target_speed_mps: Any, p: ControlParams,
               leader_accel_mps2: Any = 0.0) -> Any:
    """Along-track virtual control s'': CACC on what is followed, no faster than the cruise law, clamped."""
    xp = ops_for(speed)
    follow = features.cacc_accel(gap, speed, closing, p.standstill_m, p.time_headway_s, p.kp, p.kd,
                                 leader_accel_mps2, p.kff)
    cruise = features.cruise_accel(speed, target_speed_mps, p.cruise_gain_per_s)
    along = xp.where(present & (gap < MAX_SENSED_RANGE_M * 2.0), xp.minimum(follow, cruise), cruise)
    return xp.clip(along, -p.max_accel_mps2, p.max_accel_mps2)


def lane_keeping(z: Any, ref_offset_m: float, p: ControlParams) -> Any:
    """Lateral virtual control d'' back to the lane centre for track-frame states z [..., 5]."""
    d_dot = features.lateral_rate(z[..., 2], z[..., 3], z[..., 4], ref_offset_m)
    return features.lane_keeping_accel(z[..., 1], d_dot, p.lane_keeping_freq_radps, p.lane_keeping_damping)
