"""Classical controllers on the env's API: they read observations and return actions like a policy.

- CACC with a constant time-headway spacing policy (h = 0.6 s by default, within 0.5-0.6 s) and
  first-come-first-served crossing (FCFS): `shared.controllers`, the code the car runs;
- IDM (the human-driver model, also usable as a baseline), with FCFS yielding.
Lateral control is the lane-keeping assist (the env adds it to d'' by default); without it they
return the lane-keeping d'' themselves. Parameters: `shared.params.ControlParams` (the scenario builds
them, `Scenario.control_params`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from marlcc.shared import controllers as shared_controllers
from marlcc.shared import features
from marlcc.shared.observation import LAYOUT
from marlcc.shared.params import ControlParams
from marlcc.trainer.scenarios.base import IdmParams

ControllerConfig = ControlParams
"""The controllers' parameters: the one shared set (the name the learner's safety layer imports)."""
fcfs_terms = shared_controllers.fcfs_terms
leader_terms = shared_controllers.leader_terms


def decode(obs: torch.Tensor, name: str) -> torch.Tensor:
    """A feature in SI units from an encoded observation [..., LAYOUT.size]."""
    return LAYOUT.decode(obs, name)


def cacc_actions(obs: torch.Tensor, cfg: ControlParams, lateral: torch.Tensor | None = None) -> torch.Tensor:
    """[..., 2] virtual controls: CACC on the car ahead (cruise to the target speed without one)."""
    speed, gap, closing, present = leader_terms(obs, cfg)
    along = shared_controllers.cacc_along(speed, gap, closing, present, decode(obs, "target_speed"), cfg)
    return torch.stack([along, torch.zeros_like(along) if lateral is None else lateral], dim=-1)


def idm_actions(obs: torch.Tensor, idm: IdmParams, cfg: ControlParams,
                lateral: torch.Tensor | None = None) -> torch.Tensor:
    """[..., 2] virtual controls of the Intelligent Driver Model (with FCFS yielding if configured)."""
    speed, gap, closing, present = leader_terms(obs, cfg)
    along = features.idm_accel(gap, speed, closing, present.float(), idm.desired_speed_mps, idm.time_headway_s,
                               idm.standstill_m, idm.max_accel_mps2, idm.comfort_decel_mps2, idm.exponent)
    along = along.clamp(-cfg.max_accel_mps2, cfg.max_accel_mps2)
    return torch.stack([along, torch.zeros_like(along) if lateral is None else lateral], dim=-1)


def controller_policy(env: Any, name: str) -> Callable[[torch.Tensor], torch.Tensor]:
    """A classical controller of the simulator (CACC or IDM, with FCFS crossing) as a policy on the observation
    (`env`: a FleetEnv, whose `ctrl` holds the spacing policy)."""
    cfg = getattr(env, "ctrl", None)
    if cfg is None:
        raise ValueError(f"controller {name!r} needs a FleetEnv (its `ctrl` spacing-policy configuration)")
    if name == "cacc":
        return lambda obs: cacc_actions(obs, cfg)
    if name == "idm":
        return lambda obs: idm_actions(obs, env.scenario.idm, cfg)
    raise ValueError(f"unknown controller {name!r}; known: cacc, idm")
