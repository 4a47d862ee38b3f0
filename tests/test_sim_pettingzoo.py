import numpy as np
import torch
from pettingzoo.test import parallel_api_test

import marlcc.trainer  # noqa: F401
from marlcc.trainer.sim.env import SimConfig
from marlcc.trainer.sim.pettingzoo_env import FleetParallelEnv


def test_parallel_api():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        parallel_api_test(FleetParallelEnv("testbed", SimConfig(num_envs=1, seed=0)), num_cycles=60)
    finally:
        torch.set_num_threads(before)


def test_episode_ends_for_every_agent_on_a_crash():
    env = FleetParallelEnv("testbed", SimConfig(num_envs=1, seed=0))
    obs, infos = env.reset(seed=1)
    assert set(obs) == set(env.possible_agents) and sum(i["learning"] for i in infos.values()) == 3
    for _ in range(200):
        obs, rewards, terms, truncs, infos = env.step({a: np.ones(2, dtype=np.float32) for a in env.agents})
        if not env.agents:
            break
    assert not env.agents and all(terms.values())  # full throttle ends in a collision
