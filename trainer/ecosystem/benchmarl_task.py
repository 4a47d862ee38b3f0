"""BenchMARL tasks for the fleet scenarios: `FleetTask.TESTBED` (and RING, INTERSECTION, MERGE) build the batched
`FleetTorchEnv`, so BenchMARL's algorithms (MAPPO, IPPO, MADDPG, MASAC, QMIX, ...) train on them unmodified.

    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.algorithms import MappoConfig
    from benchmarl.models import MlpConfig
    task = FleetTask.TESTBED.get_task()                   # or get_task({"reward": "local", "env_kwargs": {...}})
    Experiment(task, MappoConfig.get_from_yaml(), MlpConfig.get_from_yaml(), seed=1,
               config=ExperimentConfig.get_from_yaml()).run()

`marlcc-train baseline` (`trainer.ecosystem.baseline`) does this with the project's settings and exports the
policy for `marlcc-train evaluate`. The agent group is the learning cars (human-driven and scripted cars are
not agents); the critic's state is the simulator's global state; continuous actions are the normalized virtual
control, discrete ones (QMIX) index `torchrl_env.ACTION_GRID`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from benchmarl.environments.common import Task, TaskClass
from torchrl.data import Composite
from torchrl.envs import EnvBase

from marlcc.trainer.ecosystem.torchrl_env import GROUP, REWARD_MODES, FleetTorchEnv
from marlcc.trainer.sim.env import SimConfig


@dataclass
class FleetTaskConfig:
    """The options of a fleet task (BenchMARL's task config); unknown keys are refused."""

    reward: str = "team"
    """team (every learner gets the team reward, MAPPO-style) or local (each car its own, IPPO-style)"""
    belief: bool = True
    """False: the simulator's no-belief ablation"""
    dgc: bool = True
    """False: raw (accel, curvature) actions instead of the feedback-linearized virtual control"""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """scenario keyword arguments (e.g. horizon_s, num_agents)"""
    render: bool = False
    """let BenchMARL render evaluation episodes (a matplotlib top view per step: slow)"""

    def __post_init__(self) -> None:
        if self.reward not in REWARD_MODES:
            raise ValueError(f"reward={self.reward!r}: choose one of {REWARD_MODES}")


class FleetTaskClass(TaskClass):
    """BenchMARL's `TaskClass` over `FleetTorchEnv` (the task's name is the scenario)."""

    def __init__(self, name: str, config: dict[str, Any] | None) -> None:
        known = {f.name for f in dataclasses.fields(FleetTaskConfig)}
        unknown = set(config or {}) - known
        if unknown:
            raise ValueError(f"unknown fleet task options {sorted(unknown)}; known: {sorted(known)}")
        super().__init__(name, dataclasses.asdict(FleetTaskConfig(**(config or {}))))

    @property
    def scenario(self) -> str:
        return self.name.lower()

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None,
                    device: Any) -> Callable[[], EnvBase]:
        cfg = FleetTaskConfig(**self.config)
        sim = SimConfig(belief=cfg.belief, dgc=cfg.dgc)
        return lambda: FleetTorchEnv(self.scenario, sim, num_envs=num_envs, seed=seed, reward=cfg.reward,
                                     continuous_actions=continuous_actions, device=device, **cfg.env_kwargs)

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return True

    def max_steps(self, env: EnvBase) -> int:
        return int(env.fleet.scenario.horizon_steps)

    def has_render(self, env: EnvBase) -> bool:
        return bool(self.config["render"])

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map

    def observation_spec(self, env: EnvBase) -> Composite:
        spec = env.full_observation_spec_unbatched.clone()
        del spec["state"]
        del spec[(GROUP, "info")]
        return spec

    def info_spec(self, env: EnvBase) -> Composite | None:
        spec = env.full_observation_spec_unbatched.clone()
        del spec["state"]
        del spec[(GROUP, "observation")]
        return spec

    def state_spec(self, env: EnvBase) -> Composite | None:
        return Composite(state=env.full_observation_spec_unbatched["state"])

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None

    @staticmethod
    def env_name() -> str:
        return "marlcc"


class FleetTask(Task):
    """The fleet scenarios as BenchMARL tasks (`get_task(config)`; without a config: `FleetTaskConfig()`)."""

    TESTBED = None
    RING = None
    INTERSECTION = None
    MERGE = None

    @staticmethod
    def associated_class():
        return FleetTaskClass

    def get_task(self, config: dict[str, Any] | None = None) -> FleetTaskClass:
        return FleetTaskClass(self.name, config or {})
