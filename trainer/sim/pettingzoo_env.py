"""A PettingZoo `ParallelEnv` over one environment of `FleetEnv` (for tools that speak PettingZoo).

Agents are "car_0" .. "car_{N-1}" (all cars: the actions of human-driven and scripted cars are
ignored, their `infos` say `learning: False`). Actions are Box(-1, 1, (2,)) scaled by the env's
`action_scale`; observations are the `LAYOUT` features. A collision terminates every agent, the
horizon truncates them; then `agents` is empty until `reset`.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marlcc.trainer.sim.env import FleetEnv, SimConfig


class FleetParallelEnv(ParallelEnv):
    metadata = {"name": "marlcc_fleet_v0", "render_modes": []}

    def __init__(self, scenario: str = "testbed", config: SimConfig | None = None, **scenario_kwargs) -> None:
        base = config or SimConfig()
        if base.num_envs != 1:
            raise ValueError(f"FleetParallelEnv runs one environment, got num_envs={base.num_envs}")
        self.env = FleetEnv(scenario, base, **scenario_kwargs)
        self.possible_agents = [f"car_{i}" for i in range(self.env.num_agents)]
        self.agents: list[str] = []
        self.render_mode = None
        self._scale = self.env.action_scale.cpu().numpy()

    @functools.cache  # noqa: B019  (PettingZoo's documented pattern: one space per agent)
    def observation_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-np.inf, np.inf, shape=(self.env.obs_dim,), dtype=np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, shape=(self.env.action_dim,), dtype=np.float32)

    def _obs(self, obs: torch.Tensor) -> dict[str, np.ndarray]:
        arr = obs[0].cpu().numpy().astype(np.float32)
        return {a: arr[i] for i, a in enumerate(self.possible_agents)}

    def _infos(self) -> dict[str, dict]:
        mask = self.env.learning_mask[0].cpu().numpy()
        return {a: {"learning": bool(mask[i])} for i, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None):
        out = self.env.reset(seed)
        self.agents = list(self.possible_agents)
        return self._obs(out.obs), self._infos()

    def step(self, actions: dict[str, np.ndarray]):
        act = np.zeros((1, self.env.num_agents, self.env.action_dim), dtype=np.float32)
        for i, a in enumerate(self.possible_agents):
            if a in actions:
                act[0, i] = np.clip(np.asarray(actions[a], dtype=np.float32), -1.0, 1.0) * self._scale
        res = self.env.step(torch.as_tensor(act, device=self.env.device))
        done = bool(res.done[0])
        collided = bool(res.info["collisions"][0] > 0)
        rewards = {a: float(res.reward[0, i]) for i, a in enumerate(self.possible_agents)}
        terminations = {a: done and collided for a in self.agents}
        truncations = {a: done and not collided for a in self.agents}
        obs, infos = self._obs(res.obs), self._infos()
        agents = self.agents
        if done:
            self.agents = []
        return ({a: obs[a] for a in agents}, {a: rewards[a] for a in agents}, terminations, truncations,
                {a: infos[a] for a in agents})
