"""A batched TorchRL env over `FleetEnv`: E envs in one `EnvBase` of batch size [E], so outside learners
(TorchRL's collectors and losses, BenchMARL) keep the simulator's batched speed.

| key                   | shape              | what |
| --------------------- | ------------------ | ---- |
| (agents, observation) | [E, L, 46] float   | `shared.observation.LAYOUT` features of each learner slot's car |
| (agents, info, car)   | [E, L] long        | the car behind each slot (the episode's learners, in car order) |
| state                 | [E, 9 N + 1] float | `FleetEnv.global_state()`: truth of every car (centralized critic) |
| (agents, action)      | [E, L, 2] in [-1, 1] | virtual control / `action_scale`; discrete: [E, L] into `ACTION_GRID` |
| (agents, reward)      | [E, L, 1]          | the team reward (`reward="team"`) or the car's own (`"local"`) |
| done, terminated, truncated | [E, 1] bool  | a collision terminates the env's episode, the horizon truncates it |

Only learning cars are agents: L = the scenario's learners per episode (fixed; `trainer.ecosystem.learners`);
human-driven and scripted cars drive by themselves and appear only in the state. A step that ends an
episode returns that episode's own last observation and state (`FleetEnv`'s `final_obs` / `final_state`);
the new episode the simulator has already started is handed over by the partial `reset` TorchRL calls
next (envs reset that had not ended start a new episode then). `set_seed(s)` reseeds the simulator and
starts new episodes in every env; without a seed the copy's seed comes from OS entropy (copies differ).
"""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from marlcc.trainer.ecosystem.learners import check_actions, copy_seed, learner_slots
from marlcc.trainer.sim.env import FleetEnv, SimConfig

GROUP = "agents"
REWARD_MODES = ("team", "local")
ACTION_GRID = torch.tensor([[along, lateral] for along in (-1.0, -0.5, 0.0, 0.5, 1.0) for lateral in (-0.5, 0.0, 0.5)])
"""[15, 2] the discrete actions (normalized virtual control) for value-based learners such as QMIX: five
along-track accelerations times three lateral ones (0 lets the lane-keeping assist hold the lane)."""


class FleetTorchEnv(EnvBase):
    """See the module docstring. `config`'s num_envs, seed and device are replaced by the arguments."""

    batch_locked = True

    def __init__(self, scenario: str = "testbed", config: SimConfig | None = None, *, num_envs: int = 16,
                 seed: int | None = None, reward: str = "team", continuous_actions: bool = True,
                 device: str | torch.device = "cpu", **scenario_kwargs) -> None:
        if reward not in REWARD_MODES:
            raise ValueError(f"reward={reward!r}: choose one of {REWARD_MODES}")
        base = dataclasses.replace(config or SimConfig(), num_envs=num_envs, seed=copy_seed(seed),
                                   device=str(device))
        self.fleet = FleetEnv(scenario, base, **scenario_kwargs)
        super().__init__(batch_size=torch.Size([num_envs]), device=self.fleet.device)
        self.reward_mode, self.continuous_actions = reward, continuous_actions
        self.slots = learner_slots(self.fleet.learning_mask)
        self.num_learners = self.slots.shape[1]
        self.group_map = {GROUP: [f"learner_{k}" for k in range(self.num_learners)]}
        self._grid = ACTION_GRID.to(self.device)
        self._scale = self.fleet.action_scale
        self._obs, self._state = self.fleet._observe(), self.fleet.global_state()
        self._fresh = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        """Envs whose simulator already runs a new episode that the next partial reset hands over."""
        self._make_specs()

    def _make_specs(self) -> None:
        e, n_l, dev = self.batch_size[0], self.num_learners, self.device
        fleet = self.fleet
        agents = (e, n_l)
        self.observation_spec = Composite(
            {GROUP: Composite(observation=Unbounded((*agents, fleet.obs_dim), device=dev),
                              info=Composite(car=Unbounded(agents, dtype=torch.long, device=dev), shape=agents),
                              shape=agents),
             "state": Unbounded((e, fleet.state_dim), device=dev)}, shape=(e,))
        if self.continuous_actions:
            action = Bounded(-1.0, 1.0, (*agents, fleet.action_dim), device=dev)
        else:
            action = Categorical(len(ACTION_GRID), agents, device=dev)
        self.action_spec = Composite({GROUP: Composite(action=action, shape=agents)}, shape=(e,))
        self.reward_spec = Composite({GROUP: Composite(reward=Unbounded((*agents, 1), device=dev), shape=agents)},
                                     shape=(e,))
        flag = Categorical(2, (e, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=(e,))

    # ---------------------------------------------------------------- EnvBase

    def _observation(self, obs: torch.Tensor, state: torch.Tensor, slots: torch.Tensor) -> dict:
        picked = obs.gather(1, slots.unsqueeze(-1).expand(-1, -1, obs.shape[-1]))
        info = TensorDict(car=slots.clone(), batch_size=slots.shape, device=self.device)
        group = TensorDict(observation=picked, info=info, batch_size=slots.shape, device=self.device)
        return {GROUP: group, "state": state}

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        e = self.batch_size[0]
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            out = self.fleet.reset(None)
            self._obs, self._state = out.obs, out.state
        else:
            stale = mask.reshape(e).to(self.device) & ~self._fresh
            if bool(stale.any()):  # reset envs that had not ended: the simulator's per-env reset
                self.fleet._reset_envs(stale)
                self.fleet._after_state_change()
                self._obs, self._state = self.fleet._observe(), self.fleet.global_state()
        self._fresh = torch.zeros_like(self._fresh)
        self.slots = learner_slots(self.fleet.learning_mask, self.num_learners)
        false = torch.zeros(e, 1, dtype=torch.bool, device=self.device)
        return TensorDict({**self._observation(self._obs, self._state, self.slots), "done": false,
                           "terminated": false.clone(), "truncated": false.clone()}, batch_size=self.batch_size,
                          device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        fleet, slots = self.fleet, self.slots
        action = tensordict.get((GROUP, "action"))
        check_actions(action)
        action = action.clamp(-1.0, 1.0) if self.continuous_actions else self._grid[action.long()]
        physical = torch.zeros(self.batch_size[0], fleet.num_agents, fleet.action_dim, device=self.device)
        physical.scatter_(1, slots.unsqueeze(-1).expand(-1, -1, fleet.action_dim), action.float() * self._scale)
        res = fleet.step(physical)
        done = res.done
        obs, state = res.obs, res.state
        if bool(done.any()):  # the ended episodes' own last observation, not the next episode's first
            obs = torch.where(done.view(-1, 1, 1), res.info["final_obs"], res.obs)
            state = torch.where(done.view(-1, 1), res.info["final_state"], res.state)
        per_car = res.reward if self.reward_mode == "local" else res.team_reward.unsqueeze(-1).expand_as(res.reward)
        reward = per_car.gather(1, slots).unsqueeze(-1)
        self._obs, self._state = res.obs, res.state
        self._fresh = self._fresh | done
        out = self._observation(obs, state, slots)
        out[GROUP].set("reward", reward)
        return TensorDict({**out, "done": done.unsqueeze(-1), "terminated": res.info["terminated"].unsqueeze(-1),
                           "truncated": res.info["truncated"].unsqueeze(-1)}, batch_size=self.batch_size,
                          device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        out = self.fleet.reset(copy_seed(seed))
        self._obs, self._state = out.obs, out.state
        self._fresh = torch.zeros_like(self._fresh)

    def render(self, mode: str = "rgb_array", env_index: int = 0) -> torch.Tensor:
        """[H, W, 3] uint8 top view of env `env_index` (the only mode: rgb_array)."""
        if mode != "rgb_array":
            raise ValueError(f"FleetTorchEnv renders mode 'rgb_array' only, got {mode!r}")
        from marlcc.trainer.ecosystem.render import top_view

        return torch.from_numpy(top_view(self.fleet, env_index))
