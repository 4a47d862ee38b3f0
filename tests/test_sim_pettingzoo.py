import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test

import marlcc.trainer  # noqa: F401
from marlcc.trainer.sim.env import SimConfig
from marlcc.trainer.sim.pettingzoo_env import FleetParallelEnv

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("agents", ["learners", "all"])
def test_parallel_api(agents):
    parallel_api_test(FleetParallelEnv("testbed", seed=0, agents=agents), num_cycles=60)


def test_parallel_seed():
    parallel_seed_test(lambda: FleetParallelEnv("testbed", horizon_s=2.0), num_cycles=40)


def test_defaults_to_one_env_and_keeps_the_config():
    env = FleetParallelEnv("testbed", SimConfig(belief=False))  # num_envs=16 in the config is replaced by 1
    assert env.env.num_envs == 1 and not env.env.config.belief


def test_episode_ends_for_every_agent_on_a_crash():
    env = FleetParallelEnv("testbed", seed=0, agents="all")
    obs, infos = env.reset(seed=1)
    assert set(obs) == set(env.possible_agents) and sum(i["learning"] for i in infos.values()) == 3
    for _ in range(200):
        obs, rewards, terms, truncs, infos = env.step({a: np.ones(2, dtype=np.float32) for a in env.agents})
        if not env.agents:
            break
    assert not env.agents and all(terms.values()) and not any(truncs.values())  # full throttle collides
    with pytest.raises(RuntimeError, match="before reset"):
        env.step({})


def test_learner_agent_list_excludes_humans():
    env = FleetParallelEnv("testbed", seed=3)
    for seed in range(4):
        obs, infos = env.reset(seed=seed)
        humans = env.env.state.human[0].numpy()
        assert env.agents == [a for i, a in enumerate(env.possible_agents) if not humans[i]]
        assert len(env.agents) == 3 and all(infos[a]["learning"] for a in env.agents)


def test_state_is_the_global_state():
    env = FleetParallelEnv("testbed", seed=0)
    env.reset(seed=5)
    assert env.state_space.shape == env.state().shape == (env.env.state_dim,)
    np.testing.assert_allclose(env.state(), env.env.global_state()[0].numpy())


def test_terminal_step_belongs_to_its_own_episode():
    """At the horizon: the state's episode fraction is 1 (the next episode's would be 0), the observations are the
    last ones of the episode (FleetEnv's final_obs) and the learning flags are the episode's, not the next's."""
    env = FleetParallelEnv("testbed", seed=0, agents="all", horizon_s=1.0)
    checked = 0
    for seed in range(6):
        _, first = env.reset(seed=seed)
        while env.agents:
            obs, _, terms, truncs, infos = env.step({a: np.zeros(2, dtype=np.float32) for a in env.agents})
        assert all(truncs.values()) and not any(terms.values())
        assert env.state()[-1] == pytest.approx(1.0)
        assert all(infos[a]["final"] and infos[a]["learning"] == first[a]["learning"] for a in infos)
        next_learning = env.env.learning_mask[0].numpy()  # the hidden next episode FleetEnv already started
        checked += int(any(first[a]["learning"] != next_learning[i] for i, a in enumerate(env.possible_agents)))
        hidden_next = env.env._observe()[0].numpy()
        assert not np.allclose(np.stack([obs[a] for a in env.possible_agents]), hidden_next)
    assert checked > 0  # some episode's successor had other humans: the flags above could have been wrong


def test_copies_with_different_seeds_differ_and_reset_draws_fresh_randomness():
    def first_obs(env):
        return np.stack(list(env.reset()[0].values()))

    assert not np.allclose(*(first_obs(FleetParallelEnv("testbed", seed=s, agents="all")) for s in (0, 1)))
    assert not np.allclose(*(first_obs(FleetParallelEnv("testbed", agents="all")) for _ in range(2)))  # OS entropy
    env = FleetParallelEnv("testbed", seed=7, agents="all")
    assert not np.allclose(first_obs(env), first_obs(env))  # reset() continues the copy's stream
    same = [FleetParallelEnv("testbed", seed=7, agents="all") for _ in range(2)]
    np.testing.assert_array_equal(*(first_obs(e) for e in same))


def test_render_rgb_array():
    env = FleetParallelEnv("testbed", seed=0, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 3  # walls and cars drawn, not a blank canvas
    with pytest.raises(ValueError, match="render_mode='rgb_array'"):
        FleetParallelEnv("testbed", seed=0).render()


def test_torchrl_pettingzoo_wrapper_masks_the_non_learners():
    """TorchRL's PettingZooWrapper (what BenchMARL's PettingZoo path uses) builds its per-agent mask from the agent
    list: with agents='learners' the mask is exactly the learning flags, episode after episode."""
    pytest.importorskip("torchrl", reason="the ecosystem extra is not installed")
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    env = PettingZooWrapper(FleetParallelEnv("testbed", seed=0, horizon_s=0.5), use_mask=True,
                            categorical_actions=False)
    check_env_specs(env)
    td = env.rollout(30, break_when_any_done=False)
    mask, learning = td["next", "car", "mask"], td["next", "car", "info", "learning"]
    assert torch.equal(mask, learning) and bool((mask.sum(-1) == 3).all())
    assert len({tuple(m.tolist()) for m in mask}) > 1  # new humans drawn in later episodes


def test_a_non_finite_action_stops_the_step():
    env = FleetParallelEnv("testbed", seed=0)
    env.reset(seed=0)
    actions = {a: np.zeros(2, dtype=np.float32) for a in env.agents}
    actions[env.agents[0]] = np.array([np.nan, 0.0], dtype=np.float32)
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(actions)
