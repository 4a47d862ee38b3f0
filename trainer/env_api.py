"""The contract between the simulator (`trainer/sim/`) and the learners (`trainer/algos/`).

Tensors are batched `[envs, agents, ...]` (E, N) on one device, float32 unless stated.
Environments auto-reset: when `done[e]` is True the returned observation of env e is already the
first of a new episode, and `info["final_*"]` hold the episode's summary values.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import torch


@dataclass
class Observation:
    obs: torch.Tensor
    """[E, N, obs_dim] each agent's local observation, built with shared.observation.LAYOUT."""
    state: torch.Tensor
    """[E, state_dim] the global state for the centralized critic (CTDE: training only)."""


@dataclass
class StepResult:
    obs: torch.Tensor
    """[E, N, obs_dim]"""
    state: torch.Tensor
    """[E, state_dim]"""
    reward: torch.Tensor
    """[E, N] each agent's local reward (IPPO uses it)."""
    team_reward: torch.Tensor
    """[E] the step's team reward (MAPPO uses it; Shapley credit splits it)."""
    done: torch.Tensor
    """[E] bool: episode ended (horizon, or a terminal collision); the env has been reset."""
    info: dict[str, torch.Tensor] = field(default_factory=dict)
    """Per-step metrics: at least `collisions` [E], and episode summaries under `final_*` where done.
    Optional, used by the learners where present: `private_cost` [E, N] (the part of `reward` that depends
    on the agent's own action alone: jerk and fuel, >= 0), `terminated` / `truncated` [E] bool (done split
    into a terminal event and the time limit), and, on a step where some env is done, `final_obs`
    [E, N, obs_dim] and `final_state` [E, state_dim]: the last observation of the ended episodes (rows of
    envs not done are meaningless). Without them a done is treated as terminal."""


class VecEnv(Protocol):
    num_envs: int
    num_agents: int
    obs_dim: int
    state_dim: int
    action_dim: int
    """2: the virtual control (s'', d'') in m/s^2, or raw (accel, curvature) with the no-DGC option."""
    action_scale: torch.Tensor
    """[action_dim] a policy output in [-1, 1] is multiplied by this before `step`."""
    learning_mask: torch.Tensor
    """[E, N] bool: agents the learner controls (human-driven IDM cars are False)."""

    def reset(self, seed: int | None = None) -> Observation: ...

    def step(self, actions: torch.Tensor) -> StepResult:
        """actions [E, N, action_dim] in physical units; entries of non-learning agents are ignored."""
        ...

    def default_actions(self) -> torch.Tensor:
        """[E, N, action_dim] the action an agent outside a coalition takes (hold speed and lane)."""
        ...

    def coalition_values(self, actions: torch.Tensor, coalitions: torch.Tensor) -> torch.Tensor:
        """Team reward of the current step had only each coalition's members taken `actions`.

        actions [E, N, action_dim]; coalitions [E, C, N] bool (True = member, else the default
        action). Returns [E, C], computed in one batched call from the current state, without
        advancing it. The full coalition equals the real step's team reward.
        """
        ...


def check_rollout_budget(args: object, counts: tuple[str, ...]) -> None:
    """Refuse a training configuration whose `counts` (attribute names) are below 1 or whose budget
    `total_env_steps` is less than one iteration of `frames_per_iteration` (num_envs * num_steps)."""
    for name in counts:
        if getattr(args, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(args, name)}")
    if args.total_env_steps < args.frames_per_iteration:
        raise ValueError(f"total_env_steps={args.total_env_steps} is less than one iteration "
                         f"(num_envs * num_steps = {args.frames_per_iteration})")
