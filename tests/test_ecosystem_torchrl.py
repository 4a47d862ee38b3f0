import pytest
import torch

pytest.importorskip("torchrl", reason="the ecosystem extra (torchrl, tensordict) is not installed")
from torchrl.envs.utils import check_env_specs  # noqa: E402

from marlcc.trainer.ecosystem.torchrl_env import ACTION_GRID, GROUP, FleetTorchEnv  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("continuous", [True, False])
def test_check_env_specs(continuous):
    env = FleetTorchEnv("testbed", num_envs=3, seed=0, continuous_actions=continuous)
    check_env_specs(env)
    assert env.batch_size == torch.Size([3]) and env.group_map[GROUP] == ["learner_0", "learner_1", "learner_2"]
    assert env.full_action_spec[GROUP, "action"].shape == ((3, 3, 2) if continuous else (3, 3))
    assert continuous or env.full_action_spec[GROUP, "action"].space.n == len(ACTION_GRID)


def test_agents_are_the_learning_cars_only():
    env = FleetTorchEnv("testbed", num_envs=6, seed=2, horizon_s=0.5)
    td = env.rollout(25, break_when_any_done=False)  # crosses an episode boundary: new humans drawn
    cars = td[GROUP, "info", "car"]  # [E, T, L]
    assert cars.shape == (6, 25, 3)
    assert not torch.equal(cars[:, 0], cars[:, -1])  # the learners changed with the episodes
    final = env.fleet.state.human.gather(1, env.slots)  # the current episode's slots hold no human
    assert not bool(final.any())


def test_terminal_step_belongs_to_its_own_episode():
    env = FleetTorchEnv("testbed", num_envs=4, seed=0, horizon_s=1.0)
    def hold_speed(tensordict):
        return tensordict.set((GROUP, "action"), torch.zeros(4, 3, 2))

    td = env.rollout(30, policy=hold_speed, break_when_any_done=False)
    done = td["next", "done"].squeeze(-1)  # [E, T]
    assert bool(done[:, 19].all()) and int(done.sum()) == 4  # the 20-step horizon, no collision
    assert not bool(td["next", "terminated"].any()) and bool(td["next", "truncated"][:, 19].all())
    assert torch.allclose(td["next", "state"][:, 19, -1], torch.ones(4))  # the ended episode's last state...
    assert torch.allclose(td["state"][:, 20, -1], torch.zeros(4))  # ...then the next episode's first
    # the terminal observation continues its episode: same cars, and closer to the step before than to the next start
    assert torch.equal(td["next", GROUP, "info", "car"][:, 19], td[GROUP, "info", "car"][:, 0])
    last, before, start = td["next", GROUP, "observation"][:, 19], td[GROUP, "observation"][:, 19], \
        td[GROUP, "observation"][:, 20]
    assert (last - before).norm() < (last - start).norm()


def test_copies_with_different_seeds_differ():
    def first(seed):
        return FleetTorchEnv("testbed", num_envs=2, seed=seed).reset()[GROUP, "observation"]

    assert torch.equal(first(5), first(5))
    assert not torch.allclose(first(5), first(6))
    assert not torch.allclose(*(FleetTorchEnv("testbed", num_envs=2).reset()[GROUP, "observation"]
                                for _ in range(2)))  # no seed: OS entropy
    env = FleetTorchEnv("testbed", num_envs=2, seed=0)
    env.set_seed(5)
    assert torch.equal(env.reset()[GROUP, "observation"], first(5))


def test_partial_reset_of_a_running_env():
    env = FleetTorchEnv("testbed", num_envs=3, seed=1)
    td = env.reset()
    for _ in range(5):
        td = env.step(td.set((GROUP, "action"), torch.zeros(3, 3, 2)))["next"]
    out = env.reset(td.set("_reset", torch.tensor([[False], [True], [False]])))
    t = out["state"][:, -1]
    assert t[1] == 0.0 and t[0] > 0.0 and t[2] > 0.0


def test_render():
    frame = FleetTorchEnv("testbed", num_envs=2, seed=0).render(env_index=1)
    assert frame.dtype == torch.uint8 and frame.shape[-1] == 3


def test_a_non_finite_action_stops_the_step():
    """A diverged learner's NaN must not reach the simulator (it would spread through every car's state)."""
    env = FleetTorchEnv("testbed", num_envs=2, seed=0)
    td = env.reset()
    action = torch.zeros(2, 3, 2)
    action[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="1 of 12 action values are NaN or inf"):
        env.step(td.set((GROUP, "action"), action))
    assert bool(torch.isfinite(env.fleet.global_state()).all())
