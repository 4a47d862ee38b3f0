"""A PettingZoo `ParallelEnv` over one environment of `FleetEnv` (for tools that speak PettingZoo).

| item          | value |
| ------------- | ----- |
| possible_agents | "car_0" .. "car_{N-1}" (every car of the scenario) |
| agents        | `agents="learners"` (default): the episode's learning cars; `"all"`: every car (others ignored) |
| infos         | `learning` (bool: a learner this episode), `final` (True on the episode's last step) |
| reset         | observations and infos of every car (the `learning` flags are the mask), then steps of `agents` only |
| observation   | Box(-inf, inf, (46,)): the `shared.observation.LAYOUT` features of the car's belief |
| state         | `state()` / `state_space`: `FleetEnv.global_state()` (truth, for a centralized critic) |
| action        | Box(-1, 1, (2,)) times the env's `action_scale`: the virtual control (s'', d'') |
| reward        | each car's local reward (`reward="local"`) or the team reward (`reward="team"`, MAPPO-style) |
| termination   | a collision terminates every agent, the horizon truncates them; then `agents` is empty until `reset` |
| render        | `render_mode="rgb_array"`: a top view of the track and the cars (`trainer.ecosystem.render`) |

Human-driven and scripted cars drive by themselves; which cars they are is drawn per episode, so with
`agents="learners"` the agent list changes at `reset` (`trainer.ecosystem.learners`).

The last step returns the ended episode's own observations, state and infos (`FleetEnv`'s
`info["final_obs"]` / `final_state`): the simulator's internal auto-reset is never visible here.

Seeding: `seed` is this copy's seed (None: fresh OS entropy, so copies differ; pass `base + copy_index`
for reproducible copies); `reset(seed=s)` reseeds, `reset()` continues the copy's random stream (a new
draw of spawn, humans and randomized parameters every episode). The config's `num_envs` and `seed` are
replaced (one env, this copy's seed): for batches use `trainer.ecosystem.torchrl_env.FleetTorchEnv`.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marlcc.trainer.ecosystem.learners import check_actions, copy_seed
from marlcc.trainer.sim.env import FleetEnv, SimConfig

AGENT_MODES = ("learners", "all")
REWARD_MODES = ("local", "team")


class FleetParallelEnv(ParallelEnv):
    metadata = {"name": "marlcc_fleet_v1", "render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, scenario: str = "testbed", config: SimConfig | None = None, *, seed: int | None = None,
                 agents: str = "learners", reward: str = "local", render_mode: str | None = None,
                 **scenario_kwargs) -> None:
        if agents not in AGENT_MODES:
            raise ValueError(f"agents={agents!r}: choose one of {AGENT_MODES}")
        if reward not in REWARD_MODES:
            raise ValueError(f"reward={reward!r}: choose one of {REWARD_MODES}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode={render_mode!r}: choose None or one of {self.metadata['render_modes']}")
        self.seed = copy_seed(seed)
        base = dataclasses.replace(config or SimConfig(), num_envs=1, seed=self.seed)
        self.env = FleetEnv(scenario, base, **scenario_kwargs)
        self.agent_mode, self.reward_mode, self.render_mode = agents, reward, render_mode
        self.possible_agents = [f"car_{i}" for i in range(self.env.num_agents)]
        self.agents: list[str] = []
        self._scale = self.env.action_scale.cpu().numpy()
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(self.env.state_dim,), dtype=np.float32)
        self._state = np.zeros(self.env.state_dim, dtype=np.float32)
        self._learning = np.zeros(self.env.num_agents, dtype=bool)
        self._reset_pending = True

    @functools.cache  # noqa: B019  (PettingZoo's documented pattern: one space per agent)
    def observation_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-np.inf, np.inf, shape=(self.env.obs_dim,), dtype=np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, shape=(self.env.action_dim,), dtype=np.float32)

    def state(self) -> np.ndarray:
        """The global state (`FleetEnv.global_state`) of the current step; the ended episode's on its last step."""
        return self._state.copy()

    def _obs(self, obs: torch.Tensor) -> dict[str, np.ndarray]:
        arr = obs[0].cpu().numpy().astype(np.float32)
        return {a: arr[i] for i, a in enumerate(self.possible_agents)}

    def _infos(self, final: bool) -> dict[str, dict]:
        return {a: {"learning": bool(self._learning[i]), "final": final} for i, a in enumerate(self.possible_agents)}

    def _live(self) -> list[str]:
        if self.agent_mode == "all":
            return list(self.possible_agents)
        return [a for i, a in enumerate(self.possible_agents) if self._learning[i]]

    def reset(self, seed: int | None = None, options: dict | None = None):
        out = self.env.reset(seed)
        self._learning = self.env.learning_mask[0].cpu().numpy().copy()
        self._state = out.state[0].cpu().numpy().astype(np.float32)
        self.agents = self._live()
        self._reset_pending = False
        return self._obs(out.obs), self._infos(final=False)  # every car: `learning` tells wrappers who acts

    def step(self, actions: dict[str, np.ndarray]):
        if self._reset_pending:
            raise RuntimeError("FleetParallelEnv.step called before reset() or after the episode ended")
        act = np.zeros((1, self.env.num_agents, self.env.action_dim), dtype=np.float32)
        for i, a in enumerate(self.possible_agents):
            if a in actions:
                act[0, i] = np.clip(np.asarray(actions[a], dtype=np.float32), -1.0, 1.0) * self._scale
        check_actions(act)
        res = self.env.step(torch.as_tensor(act, device=self.env.device))
        done = bool(res.done[0])
        terminated = bool(res.info["terminated"][0])
        per_car = res.reward[0] if self.reward_mode == "local" else res.team_reward[0].expand(self.env.num_agents)
        rewards = {a: float(per_car[i]) for i, a in enumerate(self.possible_agents)}
        # On the last step FleetEnv has already started the next episode: report the ended one's own data.
        obs_t = res.info["final_obs"] if done else res.obs
        state_t = res.info["final_state"] if done else res.state
        self._state = state_t[0].cpu().numpy().astype(np.float32)
        obs, infos = self._obs(obs_t), self._infos(final=done)
        agents = self.agents
        if done:
            self.agents = []
            self._reset_pending = True
        return ({a: obs[a] for a in agents}, {a: rewards[a] for a in agents},
                {a: done and terminated for a in agents}, {a: done and not terminated for a in agents},
                {a: infos[a] for a in agents})

    def render(self) -> np.ndarray:
        if self.render_mode != "rgb_array":
            raise ValueError("FleetParallelEnv was built with render_mode=None: pass render_mode='rgb_array' "
                             "to get a top view of the track and the cars")
        from marlcc.trainer.ecosystem.render import top_view

        return top_view(self.env, 0)

    def close(self) -> None:
        pass
