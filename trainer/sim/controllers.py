"""Classical controllers on the env's API: they read observations and return actions like a policy.

- IDM (the human-driver model, also usable as a baseline),
- CACC with a constant time-headway spacing policy (h = 0.6 s by default, within 0.5-0.6 s),
- first-come-first-served crossing (FCFS) on top of either: a car that must yield treats the
  conflict point as a standing car ahead.
Lateral control is the lane-keeping assist (the env adds it to d'' by default); without it they
return the lane-keeping d'' themselves. The laws are `shared.features` functions the car shares.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from marlcc.shared import features
from marlcc.shared.observation import LAYOUT, MAX_CONFLICT_DISTANCE_M, MAX_SENSED_RANGE_M
from marlcc.trainer.scenarios.base import IdmParams


def decode(obs: torch.Tensor, name: str) -> torch.Tensor:
    """A feature in SI units from an encoded observation [..., LAYOUT.size]."""
    i = LAYOUT.index(name)
    return obs[..., i] * LAYOUT.features[i].scale


def yield_gap(conflict_dist: torch.Tensor, speed: torch.Tensor, other_dist: torch.Tensor,
              other_speed: torch.Tensor, other_present: torch.Tensor, clearance_s: float,
              stop_margin_m: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(must_yield bool, gap to the stop point before the conflict) under FCFS."""
    must = features.fcfs_must_yield(conflict_dist, speed, other_dist, other_speed, other_present, clearance_s) > 0.5
    return must & (conflict_dist > 0.0), (conflict_dist - stop_margin_m).clamp(min=0.01)


@dataclass(frozen=True)
class ControllerConfig:
    standstill_m: float
    time_headway_s: float = 0.6
    kp: float = 0.6
    """CACC gain on the spacing error (1/s^2)."""
    kd: float = 1.8
    """CACC gain on the relative speed (1/s)."""
    fcfs: bool = True
    clearance_s: float = 1.0
    """FCFS: two arrivals closer than this are resolved in favour of the nearer car."""
    stop_margin_m: float = 0.5
    """FCFS: where a yielding car aims to stop (its reference point), before the conflict point; the env sets
    half a lane width plus half a car length, so the car stays out of the crossing lane."""
    max_accel_mps2: float = 3.0


def fcfs_terms(speed, gap, closing, present, conflict_dist, other_dist, other_speed, other_present,
               cfg: ControllerConfig):
    """The (gap, closing speed, present) a controller follows: the car ahead, or the FCFS stop point."""
    if not cfg.fcfs:
        return gap, closing, present
    must, stop_gap = yield_gap(conflict_dist, speed, other_dist, other_speed, other_present.float(),
                               cfg.clearance_s, cfg.stop_margin_m)
    use_stop = must & (~present | (stop_gap < gap))
    return (torch.where(use_stop, stop_gap, gap), torch.where(use_stop, speed, closing), present | use_stop)


def leader_terms(obs: torch.Tensor, cfg: ControllerConfig):
    """(speed, gap, closing speed, present) of what a controller follows, decoded from observations [..., O]."""
    speed = decode(obs, "own_speed")
    other = decode(obs, "conflict_other_distance")
    gap, closing, present = fcfs_terms(speed, decode(obs, "ahead_gap"), decode(obs, "ahead_closing_speed"),
                                       decode(obs, "ahead_present") > 0.5, decode(obs, "conflict_distance"),
                                       other, decode(obs, "conflict_other_speed"),
                                       other < MAX_CONFLICT_DISTANCE_M - 1e-3, cfg)
    return speed, gap, closing, present


def cacc_actions(obs: torch.Tensor, cfg: ControllerConfig, lateral: torch.Tensor | None = None) -> torch.Tensor:
    """[..., 2] virtual controls: CACC on the car ahead (cruise to the target speed without one)."""
    speed, gap, closing, present = leader_terms(obs, cfg)
    target = decode(obs, "target_speed")
    follow = features.cacc_accel(gap, speed, closing, cfg.standstill_m, cfg.time_headway_s, cfg.kp, cfg.kd)
    cruise = features.cruise_accel(speed, target)
    along = torch.where(present & (gap < MAX_SENSED_RANGE_M * 2.0), torch.minimum(follow, cruise), cruise)
    along = along.clamp(-cfg.max_accel_mps2, cfg.max_accel_mps2)
    return torch.stack([along, torch.zeros_like(along) if lateral is None else lateral], dim=-1)


def idm_actions(obs: torch.Tensor, idm: IdmParams, cfg: ControllerConfig,
                lateral: torch.Tensor | None = None) -> torch.Tensor:
    """[..., 2] virtual controls of the Intelligent Driver Model (with FCFS yielding if configured)."""
    speed, gap, closing, present = leader_terms(obs, cfg)
    along = features.idm_accel(gap, speed, closing, present.float(), idm.desired_speed_mps, idm.time_headway_s,
                               idm.standstill_m, idm.max_accel_mps2, idm.comfort_decel_mps2, idm.exponent)
    along = along.clamp(-cfg.max_accel_mps2, cfg.max_accel_mps2)
    return torch.stack([along, torch.zeros_like(along) if lateral is None else lateral], dim=-1)
