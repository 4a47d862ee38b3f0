"""The CTDE PPO learner: rewards per algorithm, GAE, checkpoints, and a short run that learns."""

import math

import numpy as np
import pytest
import torch

from marlcc.trainer import evaluate
from marlcc.trainer.algos import ppo
from marlcc.trainer.env_api import Observation, StepResult


class LinePlatoon:
    """A tiny VecEnv: N point cars on a line, each keeping 1 m behind the one ahead at 1 m/s.

    Car 0 follows a virtual leader. Action 0 is the acceleration; action 1 a lateral acceleration
    that should keep the lateral offset at zero. Local reward -(gap error^2 + speed error^2 +
    offset^2); the team reward is their sum, so coalition values are exact counterfactual steps.
    """

    dt = 0.1
    horizon = 40

    def __init__(self, num_envs: int = 16, num_agents: int = 3, seed: int = 0) -> None:
        self.num_envs, self.num_agents = num_envs, num_agents
        self.obs_dim, self.action_dim = 6, 2
        self.state_dim = 4 * num_agents
        self.action_scale = torch.tensor([2.0, 2.0])
        self.learning_mask = torch.ones(num_envs, num_agents, dtype=torch.bool)
        self.gen = torch.Generator().manual_seed(seed)
        self.z = torch.zeros(num_envs, num_agents, 4)  # gap error, speed error, offset, lateral speed
        self.t = torch.zeros(num_envs, dtype=torch.long)

    def _fresh(self, n: int) -> torch.Tensor:
        return 0.5 * torch.randn(n, self.num_agents, 4, generator=self.gen)

    def _observe(self) -> Observation:
        ahead = torch.cat([torch.zeros_like(self.z[:, :1, 1]), self.z[:, :-1, 1]], 1)
        obs = torch.cat([self.z, ahead.unsqueeze(-1), self.t.view(-1, 1, 1).expand(-1, self.num_agents, 1) / 40], -1)
        return Observation(obs=obs, state=self.z.reshape(self.num_envs, -1))

    def _next(self, z: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """z [..., N, 4], actions [..., N, 2] -> next z."""
        gap, dv, off, vy = z.unbind(-1)
        ahead_dv = torch.cat([torch.zeros_like(dv[..., :1]), dv[..., :-1]], -1)
        dv = dv + self.dt * actions[..., 0]
        gap = gap + self.dt * (ahead_dv - dv)
        vy = vy + self.dt * actions[..., 1]
        off = off + self.dt * vy
        return torch.stack([gap, dv, off, vy], -1)

    @staticmethod
    def _local_reward(z: torch.Tensor) -> torch.Tensor:
        return -(z[..., 0] ** 2 + z[..., 1] ** 2 + z[..., 2] ** 2).clamp(max=10.0)

    def reset(self, seed: int | None = None) -> Observation:
        if seed is not None:
            self.gen.manual_seed(seed)
        self.z = self._fresh(self.num_envs)
        self.t.zero_()
        return self._observe()

    def default_actions(self) -> torch.Tensor:
        return torch.zeros(self.num_envs, self.num_agents, self.action_dim)

    def coalition_values(self, actions: torch.Tensor, coalitions: torch.Tensor) -> torch.Tensor:
        mixed = torch.where(coalitions.unsqueeze(-1), actions.unsqueeze(1), self.default_actions().unsqueeze(1))
        z = self._next(self.z.unsqueeze(1).expand(-1, coalitions.shape[1], -1, -1), mixed)
        return self._local_reward(z).sum(-1)

    def step(self, actions: torch.Tensor) -> StepResult:
        self.z = self._next(self.z, actions)
        reward = self._local_reward(self.z)
        self.t += 1
        done = self.t >= self.horizon
        info = {"collisions": (self.z[..., 2].abs() > 1.5).any(-1).float(),
                "final_steps": torch.full((self.num_envs,), 40.0),
                "spacing_error": self.z[..., 0].abs().mean(-1)}
        if done.any():
            self.z[done] = self._fresh(int(done.sum()))
            self.t[done] = 0
        o = self._observe()
        return StepResult(o.obs, o.state, reward, reward.sum(-1), done, info)


def small_args(**kw) -> ppo.Args:
    base = dict(scenario="line", algorithm="marlcc", seed=3, num_envs=16, num_steps=40, total_env_steps=16 * 40 * 12,
                update_epochs=4, num_minibatches=4, learning_rate=1e-3, anneal_lr=False, shapley_samples=16)
    base.update(kw)
    return ppo.Args(**base)


def test_the_fake_env_coalition_values_match_the_step():
    env = LinePlatoon(num_envs=4, num_agents=3)
    env.reset(seed=1)
    actions = torch.randn(4, 3, 2)
    full = torch.ones(4, 1, 3, dtype=torch.bool)
    expected = env.coalition_values(actions, full)[:, 0]
    assert torch.allclose(env.step(actions).team_reward, expected)


@pytest.mark.parametrize("algorithm, kw", [
    ("marlcc", {}), ("mappo", {}), ("ippo", {}), ("marlcc", {"no_shapley": True}),
])
def test_agent_rewards_by_algorithm(algorithm, kw):
    env = LinePlatoon(num_envs=4, num_agents=3)
    learner = ppo.Learner(small_args(algorithm=algorithm, num_envs=4, **kw), env=env)
    actions = torch.rand(4, 3, 2) * 2 - 1
    mask = env.learning_mask
    credit = None if (algorithm != "marlcc" or kw) else learner.shapley_credit(actions, mask)
    result = env.step(actions)
    r = learner.agent_rewards(result, mask, credit)
    if algorithm == "ippo":
        assert torch.equal(r, result.reward)
    elif algorithm == "mappo":
        assert torch.equal(r, result.team_reward.unsqueeze(1).expand(4, 3))
    else:  # the Shapley credits, or the equal split, sum to the team reward
        assert torch.allclose(r.sum(1), result.team_reward, atol=1e-5)
        if not kw:
            assert not torch.allclose(r, result.team_reward.unsqueeze(1).expand(4, 3) / 3, atol=1e-3)


def test_gae_matches_a_hand_computation():
    rewards = torch.tensor([1.0, 2.0, 3.0]).view(3, 1, 1)
    values = torch.tensor([0.5, 0.4, 0.3]).view(3, 1, 1)
    dones = torch.tensor([0.0, 1.0, 0.0]).view(3, 1)
    next_value = torch.tensor([[0.2]])
    g, lam = 0.9, 0.8
    adv, ret = ppo.compute_gae(rewards, values, dones, next_value, g, lam)
    d2 = 3.0 + g * 0.2 - 0.3
    d1 = 2.0 - 0.4  # the episode ended at t = 1: no bootstrap, no carry from t = 2
    d0 = 1.0 + g * 0.4 - 0.5
    expected = torch.tensor([d0 + g * lam * d1, d1, d2]).view(3, 1, 1)
    assert torch.allclose(adv, expected)
    assert torch.allclose(ret, expected + values)


def test_running_norm_matches_batch_statistics():
    norm = ppo.RunningNorm(3)
    data = torch.randn(500, 3, generator=torch.Generator().manual_seed(0)) * torch.tensor([1.0, 5.0, 0.1]) + 2.0
    for chunk in data.split(100):
        norm.update(chunk)
    assert torch.allclose(norm.mean, data.mean(0).double().float(), atol=1e-4)
    assert torch.allclose(norm.var, data.var(0, unbiased=False), rtol=1e-3)


def test_bad_args_are_refused_with_a_reason():
    with pytest.raises(ValueError, match="algorithm 'ddpg'"):
        small_args(algorithm="ddpg")
    with pytest.raises(ValueError, match="ablation of marlcc"):
        small_args(algorithm="mappo", no_shapley=True)
    with pytest.raises(ValueError, match="less than one iteration"):
        small_args(total_env_steps=10)


def test_checkpoint_resume_continues_identically():
    a = ppo.Learner(small_args(total_env_steps=16 * 40 * 3), env=LinePlatoon(seed=5))
    a.iterate()
    ckpt = a.state_dict()
    b = ppo.Learner(small_args(total_env_steps=16 * 40 * 3), env=LinePlatoon(seed=5))
    b.load_state_dict(ckpt)
    assert b.iteration == 1 and b.global_step == a.global_step
    for pa, pb in zip(a.agent.parameters(), b.agent.parameters(), strict=True):
        assert torch.equal(pa, pb)
    actor = ppo.actor_from_checkpoint(ckpt)
    obs = torch.randn(7, 6)
    assert torch.equal(actor(obs), a.agent.actor(obs))


@pytest.mark.parametrize("algorithm", ["marlcc", "mappo"])
def test_short_training_improves_the_return(algorithm):
    torch.set_num_threads(1)
    learner = ppo.Learner(small_args(algorithm=algorithm), env=LinePlatoon(seed=7))
    returns = []
    while not learner.done:
        stats = learner.iterate()
        returns.append(stats["episode_return"])
        assert math.isfinite(stats["policy_loss"]) and math.isfinite(stats["value_loss"])
    first, last = sum(returns[:2]) / 2, sum(returns[-2:]) / 2
    assert last > first + 0.25 * abs(first), returns


def test_evaluation_metrics_follow_the_episode():
    env = LinePlatoon(num_envs=2, num_agents=3, seed=2)
    zero = evaluate.actor_policy(lambda obs: torch.zeros(*obs.shape[:-1], 2), env.action_scale)
    # replay the same episodes by hand for the reference figures
    ref = LinePlatoon(num_envs=2, num_agents=3, seed=2)
    ref.reset(seed=4)
    spacing, ret = [], torch.zeros(2)
    for _ in range(ref.horizon):
        r = ref.step(torch.zeros(2, 3, 2))
        spacing.append(r.info["spacing_error"])
        ret += r.team_reward
    episodes = evaluate.run_episodes(env, zero, episodes=2, seed=4)
    assert len(episodes) == 2 and all(ep["steps"] == 40 for ep in episodes)
    rms = torch.stack(spacing).pow(2).mean(0).sqrt()
    assert sorted(ep["spacing_error_rms_m"] for ep in episodes) == pytest.approx(sorted(rms.tolist()), rel=1e-6)
    assert sorted(ep["return"] for ep in episodes) == pytest.approx(sorted(ret.tolist()), rel=1e-5)
    agg = evaluate.aggregate(episodes)
    assert agg["episodes"] == 2 and agg["collision_free_episodes"] == sum(ep["collisions"] == 0 for ep in episodes)
    assert agg["final_steps"]["mean"] == 40.0


def test_trajectory_metrics_on_a_hand_made_platoon():
    geo = evaluate.FleetGeometry(lap_m=12.0, length_m=0.5, standstill_m=0.3, headway_s=0.6,
                                 conflict_points=((0.0, 6.0),), zone_m=0.4)
    t = np.arange(50) * 0.1
    s = (np.array([0.0, 4.0, 8.0]) + 1.0 * t[:, None]) % 12.0  # three cars 4 m apart at 1 m/s
    d = np.tile([0.01, -0.02, 0.03], (50, 1))
    truth = np.stack([s, d, np.ones_like(s)], -1)
    m = evaluate.trajectory_metrics(truth, geo)
    assert m["spacing_error_rms_m"] == pytest.approx(4.0 - 0.5 - (0.3 + 0.6))  # gap 3.5, desired 0.9
    assert m["min_gap_m"] == pytest.approx(3.5)
    assert m["string_stability_max_gain"] == pytest.approx(1.0)
    assert m["lane_deviation_max_m"] == pytest.approx(0.03)
    assert m["crossing_conflicts"] == 0
    s2 = s.copy()
    s2[:, 1] = (s[:, 0] + 6.0) % 12.0  # car 1 half a lap ahead of car 0: both at the crossing at once
    assert evaluate.trajectory_metrics(np.stack([s2, d, np.ones_like(s)], -1), geo)["crossing_conflicts"] >= 1


@pytest.mark.slow
def test_cli_train_resume_export_evaluate(tmp_path, capsys):
    """The whole `marlcc-train` path on the real simulator, tiny: train, resume, export, evaluate the ONNX."""
    import csv
    import json

    from marlcc.trainer import cli

    run = tmp_path / "run"
    base = ["train", "--scenario", "testbed", "--num-envs", "4", "--num-steps", "16", "--seed", "5",
            "--env", "horizon_s=1.0", "--run-dir", str(run), "--quiet", "--update-epochs", "1"]
    assert cli.main([*base, "--budget", "64"]) == 0
    with pytest.raises(SystemExit, match="exists; pass --resume"):
        cli.main([*base, "--budget", "64"])
    with pytest.raises(SystemExit, match="different settings.*'seed'"):
        cli.main([*base, "--budget", "128", "--resume", "--seed", "6"])
    assert cli.main([*base, "--budget", "128", "--resume"]) == 0
    rows = list(csv.DictReader((run / "progress.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [1, 2] and int(rows[-1]["global_step"]) == 128
    assert any((run / "tb").iterdir())
    onnx_path = tmp_path / "policy.onnx"
    assert cli.main(["export", "--checkpoint", str(run / "checkpoint.pt"), "--out", str(onnx_path),
                     "--check", "1000"]) == 0
    report_path = tmp_path / "eval.json"
    assert cli.main(["evaluate", "--onnx", str(onnx_path), "--episodes", "2", "--num-envs", "2",
                     "--env", "horizon_s=1.0", "--json", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert report["scenario"] == "testbed" and report["aggregate"]["episodes"] == 2
    assert report["episodes"][0]["spacing_error_rms_m"] is not None
    assert "collision-free" in capsys.readouterr().out


@pytest.mark.slow
def test_imitation_pretraining_copies_the_controller():
    """DAgger on the real simulator: afterwards the actor's mean is close to CACC's actions, before it was not."""
    torch.set_num_threads(1)
    args = small_args(scenario="testbed", algorithm="mappo", num_envs=4, num_steps=16, total_env_steps=4 * 16 * 20,
                      pretrain_controller="cacc", pretrain_steps=40, pretrain_rounds=2, pretrain_epochs=100,
                      env_kwargs={"human_fraction": 0.0, "horizon_s": 5.0})
    learner = ppo.Learner(args)
    obs, targets, _ = learner._drive_and_label(drive_with_actor=False)
    with torch.no_grad():
        before = ((learner.agent.actor.mean(obs) - targets) ** 2).mean().item()
    stats = learner.pretrain()
    with torch.no_grad():
        after = ((learner.agent.actor.mean(obs) - targets) ** 2).mean().item()
    assert learner.pretrained and stats["imitation_samples"] == 2 * 40 * 4 * 5  # rounds, steps, envs, cars
    assert after < 0.5 * before, (before, after)  # on held-out states of the controller
    assert learner.global_step == 3 * 40 * 4  # the imitation frames count in the budget


@pytest.mark.slow
def test_bc_regularized_ppo_pulls_the_actor_towards_the_controller():
    """Same seed, same PPO: with bc_coef the actor ends nearer CACC's actions than without it."""
    torch.set_num_threads(1)

    def distance(bc_coef: float) -> float:
        args = small_args(scenario="testbed", algorithm="mappo", num_envs=4, num_steps=16,
                          total_env_steps=4 * 16 * 20, pretrain_controller="cacc", pretrain_steps=4,
                          pretrain_rounds=1, pretrain_epochs=1, bc_coef=bc_coef,
                          env_kwargs={"human_fraction": 0.0, "horizon_s": 5.0})
        learner = ppo.Learner(args)
        for _ in range(6):
            learner.iterate()
        obs, targets, _ = learner._drive_and_label(drive_with_actor=False)
        with torch.no_grad():
            return ((learner.agent.actor.mean(obs) - targets) ** 2).sum(-1).mean().item()

    free, regularized = distance(0.0), distance(5.0)
    assert regularized < 0.5 * free, (free, regularized)
    with pytest.raises(ValueError, match="set pretrain_controller"):
        small_args(bc_coef=1.0)


def test_init_from_starts_a_new_run_from_a_checkpoints_networks():
    torch.manual_seed(0)
    source = ppo.Learner(small_args(seed=1, total_env_steps=16 * 40), env=LinePlatoon(seed=1))
    source.iterate()
    ckpt = source.state_dict()
    tuned = ppo.Learner(small_args(seed=2, init_log_std=-2.0), env=LinePlatoon(seed=2))
    tuned.init_from(ckpt)
    obs = torch.randn(8, source.env.obs_dim)
    with torch.no_grad():
        assert torch.equal(tuned.agent.actor.mean(obs), source.agent.actor.mean(obs))
        assert torch.allclose(tuned.agent.actor.log_std, torch.full_like(tuned.agent.actor.log_std, -2.0))
    assert tuned.pretrained and tuned.iteration == 0
    ckpt["dims"] = {**ckpt["dims"], "obs": ckpt["dims"]["obs"] + 1}
    with pytest.raises(ValueError, match="do not fit"):
        tuned.init_from(ckpt)
