"""The CTDE PPO learner: rewards per algorithm, GAE, checkpoints, and a short run that learns."""

import math
from collections.abc import Callable

import numpy as np
import pytest
import torch

from marlcc.trainer import evaluate, shapley
from marlcc.trainer.algos import imitation, ppo
from marlcc.trainer.env_api import Observation, StepResult


class LinePlatoon:
    """A tiny VecEnv: N point cars on a line, each keeping 1 m behind the one ahead at 1 m/s.

    Car 0 follows a virtual leader. Action 0 is the acceleration; action 1 a lateral acceleration
    that should keep the lateral offset at zero. Local reward -(gap error^2 + speed error^2 +
    offset^2) - the private cost 0.01 |a|^2; the team reward is their sum. Episodes end on the time
    limit (truncated, with the last observation).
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

    def upstream(self, hops: int) -> torch.Tensor:
        """[E, N, N] car i and the `hops` cars behind it (car i + 1 follows car i)."""
        i = torch.arange(self.num_agents)
        behind = i.view(1, -1) - i.view(-1, 1)
        return ((behind >= 0) & (behind <= hops)).expand(self.num_envs, -1, -1)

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

    def step(self, actions: torch.Tensor) -> StepResult:
        self.z = self._next(self.z, actions)
        private = 0.01 * (actions ** 2).sum(-1)
        reward = self._local_reward(self.z) - private
        self.t += 1
        done = self.t >= self.horizon
        info = {"collisions": (self.z[..., 2].abs() > 1.5).any(-1).float(),
                "final_steps": torch.full((self.num_envs,), 40.0),
                "spacing_error": self.z[..., 0].abs().mean(-1),
                "private_cost": private, "terminated": torch.zeros_like(done), "truncated": done}
        if done.any():
            final = self._observe()
            info["final_obs"], info["final_state"] = final.obs, final.state
            self.z[done] = self._fresh(int(done.sum()))
            self.t[done] = 0
        o = self._observe()
        return StepResult(o.obs, o.state, reward, reward.sum(-1), done, info)


def small_args(**kw) -> ppo.Args:
    base = dict(scenario="line", algorithm="marlcc", seed=3, num_envs=16, num_steps=40, total_env_steps=16 * 40 * 12,
                update_epochs=4, num_minibatches=4, learning_rate=1e-3, anneal_lr=False, shapley_samples=16,
                init_log_std=-1.0, init_log_std_lateral=None, noise_hold_steps=1)  # LinePlatoon charges no jerk
    base.update(kw)
    return ppo.Args(**base)


@pytest.mark.parametrize("algorithm", ["marlcc", "mappo", "ippo"])
def test_reward_streams_by_algorithm(algorithm):
    env = LinePlatoon(num_envs=4, num_agents=3)
    learner = ppo.Learner(small_args(algorithm=algorithm, num_envs=4), env=env)
    result = env.step(torch.rand(4, 3, 2) * 2 - 1)
    r = learner.reward_streams(result, env.learning_mask)
    if algorithm == "ippo":
        assert torch.equal(r[..., 0], result.reward)
    elif algorithm == "mappo":
        assert torch.equal(r[..., 0], result.team_reward.unsqueeze(1).expand(4, 3))
    else:  # the team task (private costs taken out) and each agent's own cost, on the team reward's scale
        private = result.info["private_cost"]
        assert r.shape == (4, 3, 2)
        assert torch.allclose(r[..., 1], -private / 3)
        assert torch.allclose(r[..., 0] + r[..., 1].sum(-1, keepdim=True), result.team_reward.unsqueeze(1))


def test_upstream_credit_sums_each_cars_group_and_learns_without_the_action_critic():
    """--upstream-credit k: car i's task stream is the task reward (private costs taken out) of itself and the k
    cars behind it, in team units; with the whole team as every car's group it is the team's task stream."""
    env = LinePlatoon(num_envs=4, num_agents=4)
    learner = ppo.Learner(small_args(num_envs=4, upstream_credit=1), env=env)
    assert learner.agent.action_critic is None
    result = env.step(torch.rand(4, 4, 2) * 2 - 1)
    result.team_reward = result.reward.mean(-1)  # the fleet env's team reward (LinePlatoon's is the sum)
    mask = torch.tensor([[True, True, False, True]] * 4)
    task = result.reward / 4 + torch.where(mask, result.info["private_cost"], torch.zeros(4, 4)) / 4
    r = learner.reward_streams(result, mask, env.upstream(1))
    assert torch.allclose(r[..., 0], task + torch.cat([task[:, 1:], torch.zeros(4, 1)], 1))  # i and i + 1
    team = learner.reward_streams(result, mask)
    everyone = learner.reward_streams(result, mask, torch.ones(4, 4, 4, dtype=torch.bool))
    assert torch.allclose(everyone, team, atol=1e-6)
    stats = learner.iterate()
    assert math.isfinite(stats["policy_loss"]) and "credit_weight" not in stats
    assert learner.provenance()["credit"].startswith("shapley upstream k=1")
    with pytest.raises(ValueError, match="upstream_credit"):
        small_args(algorithm="ippo", upstream_credit=2)


def test_marlcc_pays_each_car_the_reward_terms_named_its_own():
    """--own-terms: the named terms go to each learner's own stream, the rest (and the humans' terms) stay in the
    team's task stream; the two still add up to the team reward."""
    env = LinePlatoon(num_envs=4, num_agents=3)
    learner = ppo.Learner(small_args(num_envs=4, own_terms=("track", "fuel")), env=env)
    result = env.step(torch.rand(4, 3, 2) * 2 - 1)
    gen = torch.Generator().manual_seed(0)
    terms = {name: torch.randn(4, 3, generator=gen) for name in ("track", "fuel", "spacing")}
    result.reward = sum(terms.values())
    result.team_reward = result.reward.mean(-1)
    result.info["reward_terms"] = terms
    mask = torch.tensor([[True, True, False]] * 4)
    r = learner.reward_streams(result, mask)
    own = torch.where(mask, terms["track"] + terms["fuel"], torch.zeros(4, 3))
    assert torch.allclose(r[..., 1], own / 3)
    assert torch.allclose(r[..., 0] + r[..., 1].sum(-1, keepdim=True), result.team_reward.unsqueeze(1))
    learner.args.own_terms = ("track", "speed")
    with pytest.raises(ValueError, match="speed"):
        learner.reward_streams(result, mask)


def test_a_human_pays_no_private_cost_to_the_learners():
    env = LinePlatoon(num_envs=2, num_agents=3)
    learner = ppo.Learner(small_args(num_envs=2), env=env)
    mask = torch.tensor([[True, False, True], [True, True, True]])
    r = learner.reward_streams(env.step(torch.ones(2, 3, 2)), mask)
    assert r[0, 1, 1] == 0.0 and r[0, 0, 1] < 0.0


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
    # a time limit at t = 1 bootstraps from the last observation's value (0.7), still without carry
    bootstrap = torch.tensor([0.0, 0.7, 0.0]).view(3, 1, 1)
    adv, _ = ppo.compute_gae(rewards, values, dones, next_value, g, lam, bootstrap)
    d1 = 2.0 + g * 0.7 - 0.4
    assert torch.allclose(adv, torch.tensor([d0 + g * lam * d1, d1, d2]).view(3, 1, 1))


def test_gae_with_value_streams_is_per_stream():
    rewards = torch.randn(5, 2, 3, 2)
    values = torch.randn(5, 2, 3, 2)
    dones = torch.zeros(5, 2)
    dones[2, 1] = 1.0
    nxt = torch.randn(2, 3, 2)
    adv, _ = ppo.compute_gae(rewards, values, dones, nxt, 0.9, 0.8)
    for h in range(2):
        ref, _ = ppo.compute_gae(rewards[..., h], values[..., h], dones, nxt[..., h], 0.9, 0.8)
        assert torch.allclose(adv[..., h], ref)


def test_truncation_bootstraps_from_the_true_last_observation():
    """The learner's bootstrap at a time limit is the value of info['final_obs'], not of the next episode."""
    env = LinePlatoon(num_envs=2, num_agents=3, seed=4)
    learner = ppo.Learner(small_args(num_envs=2, num_steps=env.horizon, total_env_steps=2 * 40 * 2), env=env)
    rollout, _ = learner.collect()
    last = rollout.dones.nonzero()
    assert last.shape[0] == 2 and (last[:, 0] == env.horizon - 1).all()
    assert rollout.bootstrap[-1].abs().sum() > 0 and rollout.bootstrap[:-1].abs().sum() == 0
    assert not torch.allclose(rollout.bootstrap[-1], learner.agent.value(learner._next.state, learner._next.obs))


def test_the_value_normalizer_keeps_the_critics_values_and_clipping_sees_one_scale():
    """After the return statistics move (PopArt), the denormalized values are unchanged and the critic's
    normalized output equals the old values re-normalized: value clipping then clips no sample at once."""
    torch.manual_seed(0)
    agent = ppo.Agent(6, 12, 2, heads=2)
    state, obs = torch.randn(64, 12), torch.randn(64, 3, 6)
    before = agent.value(state, obs)
    agent.update_value_norm(torch.randn(500, 2) * torch.tensor([50.0, 0.1]) + torch.tensor([100.0, -3.0]))
    assert torch.allclose(agent.value(state, obs), before, rtol=1e-4, atol=1e-3)
    renormalized = agent.value_norm(before)
    assert torch.allclose(agent.critic(state, obs), renormalized, atol=1e-4)


def test_the_value_loss_is_not_clipped_away_in_training():
    learner = ppo.Learner(small_args(algorithm="mappo"), env=LinePlatoon(seed=7))
    first = [learner.iterate()["value_clipfrac_first"] for _ in range(3)]
    assert max(first) < 0.01, first  # before the fix, 82-98 % of the first minibatch was clipped out


def _marlcc_advantages_with(credit: Callable[[torch.Tensor], torch.Tensor] | None):
    """MARL-CC's advantages on a 3-car platoon (car 2 human) after 3 iterations, with the Shapley credit
    replaced by credit(team-task advantage [T, E]) -> [T, E, N] (None: the learner's own critic)."""
    env = LinePlatoon(num_envs=8, num_agents=3, seed=1)
    env.learning_mask[:, 2] = False
    learner = ppo.Learner(small_args(num_envs=8, num_steps=20, total_env_steps=8 * 20 * 10), env=env)
    for _ in range(3):
        learner.iterate()
    rollout, nxt = learner.collect()
    adv_h, _ = ppo.compute_gae(rollout.rewards, rollout.values, rollout.dones, nxt, 0.99, 0.95, rollout.bootstrap)
    mask = rollout.mask
    task = (adv_h[..., 0] * mask).sum(-1) / mask.sum(-1)
    if credit is not None:
        learner.shapley_credit = lambda r: torch.where(r.mask, credit(task), torch.zeros_like(r.mask, dtype=task.dtype))
    out, stats = learner.advantages(rollout, adv_h)
    return learner, rollout, out - adv_h[..., 1], task, stats


def test_marlcc_gives_every_learner_the_unexplained_team_advantage_in_full():
    """A critic that explains nothing leaves each learner the whole team-task advantage (MAPPO's signal), not
    1/n of it: an equal split weighed a car's own fuel cost n times its part of the task (the ring learners
    slowed to 3.1 m/s)."""
    _, rollout, own, task, stats = _marlcc_advantages_with(lambda t: torch.zeros(*t.shape, 3))
    learners = rollout.mask
    assert stats["credit_weight"] == 0.0
    assert torch.allclose(own[learners], task.unsqueeze(-1).expand_as(own)[learners], atol=1e-5)


def test_marlcc_credits_that_explain_the_team_advantage_replace_it():
    """Credits that explain the team-task advantage exactly (here 3/4 to car 0, 1/4 to car 1) are what each
    learner gets, they sum to the team's, and the human (mask False) gets nothing from the critic."""
    _, rollout, own, task, stats = _marlcc_advantages_with(
        lambda t: torch.stack([0.75 * t, 0.25 * t, torch.zeros_like(t)], -1))
    assert abs(stats["credit_weight"] - 1.0) < 1e-4
    assert torch.allclose(own[..., 0], 0.75 * task, atol=1e-4)
    assert torch.allclose(own[..., 1], 0.25 * task, atol=1e-4)
    assert torch.allclose(own[..., :2].sum(-1), task, atol=1e-4)


def test_marlcc_shapley_credit_scores_learners_only():
    learner, rollout, _, _, stats = _marlcc_advantages_with(None)
    phi = learner.shapley_credit(rollout)
    assert (phi[..., 2] == 0).all() and phi[..., :2].abs().mean() > 0
    assert "q_loss" in stats and math.isfinite(stats["credit_explained_variance"])


def test_additive_critic_closed_form_equals_every_coalition_method():
    """With the additive action critic the learner skips the coalitions (mc, factorised): its closed-form
    credit must equal what the exact 2^N game and Monte Carlo permutations give on the same critic."""
    env = LinePlatoon(num_envs=8, num_agents=5, seed=3)
    env.learning_mask[:, 4] = False
    learner = ppo.Learner(small_args(num_envs=8, num_steps=10, total_env_steps=8 * 10 * 5, shapley_method="mc",
                                     shapley_samples=4), env=env)
    learner.iterate()
    rollout, _ = learner.collect()
    with torch.no_grad():  # a critic with non-trivial gains, so that the credits are far from zero
        for p in learner.agent.action_critic.net.parameters():
            p.normal_(0.0, 0.3)
    closed = learner.shapley_credit(rollout)
    T, E, N, A = rollout.actions.shape
    for method in ("exact", "mc", "factorised"):
        plan = shapley.make_plan(method, T * E, N, 6, generator=torch.Generator().manual_seed(0))
        values = ppo.coalition_advantages(learner.agent.action_critic, rollout.state.reshape(T * E, -1),
                                          rollout.actions.reshape(T * E, N, A), rollout.means.reshape(T * E, N, A),
                                          rollout.mask.reshape(T * E, N), plan.coalitions)
        reference = plan.credit(values).reshape(T, E, N)
        assert torch.allclose(closed, reference, atol=1e-4 * reference.abs().max().item()), method
    assert closed[..., :4].abs().mean() > 1e-3 and (closed[..., 4] == 0).all()
    assert learner.provenance()["credit"] == "shapley-q closed form (additive critic)"


class DelayedPayoff:
    """A hand-made game: agent 0's action pays the team 8 steps later (+a_0), agent 1's action is ignored,
    and there is nothing else to learn. The credit of agent 0's positive deviations must be positive."""

    def __init__(self, num_envs: int = 32, delay: int = 8, seed: int = 0) -> None:
        self.num_envs, self.num_agents, self.obs_dim, self.action_dim = num_envs, 2, 3, 2
        self.state_dim, self.delay, self.horizon = 2, delay, 30
        self.action_scale = torch.ones(2)
        self.learning_mask = torch.ones(num_envs, 2, dtype=torch.bool)
        self.gen = torch.Generator().manual_seed(seed)
        self.pending = torch.zeros(num_envs, delay)
        self.t = torch.zeros(num_envs, dtype=torch.long)

    def _observe(self) -> Observation:
        frac = (self.t.float() / self.horizon).view(-1, 1, 1).expand(-1, 2, 1)
        obs = torch.cat([frac, torch.zeros(self.num_envs, 2, 2)], -1)
        return Observation(obs, torch.stack([self.t.float() / self.horizon, self.pending.sum(-1)], -1))

    def reset(self, seed: int | None = None) -> Observation:
        self.pending.zero_()
        self.t.zero_()
        return self._observe()

    def step(self, actions: torch.Tensor) -> StepResult:
        paid = self.pending[:, 0].clone()
        self.pending = torch.cat([self.pending[:, 1:], actions[:, 0, :1]], 1)
        self.t += 1
        done = self.t >= self.horizon
        reward = paid.unsqueeze(1).expand(-1, 2) / 2
        info = {"collisions": torch.zeros(self.num_envs), "truncated": done, "terminated": torch.zeros_like(done)}
        if done.any():
            final = self._observe()
            info["final_obs"], info["final_state"] = final.obs, final.state
            self.pending[done] = 0.0
            self.t[done] = 0
        o = self._observe()
        return StepResult(o.obs, o.state, reward, paid, done, info)


def test_shapley_credit_finds_an_action_that_pays_off_steps_later():
    torch.manual_seed(0)
    env = DelayedPayoff()
    args = small_args(num_envs=32, num_steps=30, total_env_steps=32 * 30 * 40, learning_rate=0.0,
                      init_log_std=-1.0, q_epochs=8, gamma=0.99, gae_lambda=0.95, target_kl=None)
    learner = ppo.Learner(args, env=env)
    for _ in range(15):  # the policy stays put (lr 0): only the action-value critic learns
        learner.iterate()
    rollout, _ = learner.collect()
    phi = learner.shapley_credit(rollout)
    deviation = (rollout.actions - rollout.means).clamp(-1, 1)[..., 0]  # the sampled actions' deviations
    corr0 = torch.corrcoef(torch.stack([phi[..., 0].flatten(), deviation[..., 0].flatten()]))[0, 1]
    assert corr0 > 0.5, corr0
    assert phi[..., 0][deviation[..., 0] > 0.2].mean() > 0
    # agent 1's action is ignored: an equal split would give it as much as agent 0 (ratio ~1); the critic refit on
    # one rollout gives it 0.29-0.42 of agent 0's credit (seeds 0-5, 2026-12-17), spurious but well below
    assert phi[..., 1].abs().mean() < 0.5 * phi[..., 0].abs().mean()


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
def test_short_training_improves_the_deterministic_return(algorithm):
    """Fixed seed: the deterministic policy's evaluation return (not the noisy training return) improves."""
    torch.set_num_threads(1)
    learner = ppo.Learner(small_args(algorithm=algorithm), env=LinePlatoon(seed=7))

    def evaluation_return() -> float:
        policy = evaluate.actor_policy(learner.agent.actor, learner.env.action_scale)
        episodes = evaluate.run_episodes(LinePlatoon(num_envs=8, seed=11), policy, episodes=8, seed=123)
        return sum(ep["return"] for ep in episodes) / len(episodes)

    first = evaluation_return()
    while not learner.done:
        stats = learner.iterate()
        assert math.isfinite(stats["policy_loss"]) and math.isfinite(stats["value_loss"])
    last = evaluation_return()
    assert last > first + 0.25 * abs(first), (first, last)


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
def test_the_best_validation_of_a_resumed_run_counts_only_collision_free_evaluations(tmp_path):
    from marlcc.trainer import cli

    path = tmp_path / "progress.csv"
    path.write_text("iteration,eval_return,eval_collision_free\n1,,\n2,150.5,8\n3,170.0,7\n4,160.0,8\n")
    assert cli.best_validation(path, 8) == 160.0  # 170 had a collision
    assert cli.best_validation(path, 16) == -math.inf


def test_selection_ranks_clean_kept_validations_and_keeps_the_best_clean_revalidation(tmp_path):
    from marlcc.trainer import cli

    path = tmp_path / "progress.csv"
    path.write_text("iteration,eval_return,eval_collision_free\n3,150.0,4\n6,175.0,3\n9,170.0,4\n12,165.0,4\n"
                    "15,168.0,4\n")
    validations = cli.clean_validations(path)
    assert validations == {3: 150.0, 9: 170.0, 12: 165.0, 15: 168.0}  # 6 had a collision on 1 of its 4
    assert cli.selection_candidates(validations, {3, 6, 9, 15}, 2) == [9, 15]  # 12 was not kept
    results = [{"iteration": 9, "return": 160.0, "episodes": 16, "collision_free": 16},
               {"iteration": 15, "return": 166.0, "episodes": 16, "collision_free": 16},
               {"iteration": 3, "return": 190.0, "episodes": 16, "collision_free": 15}]
    assert cli.selected(results)["iteration"] == 15  # the best re-validation with no collision, not the logged best
    assert cli.selected(results[2:]) is None


def test_cli_select_copies_the_best_revalidated_kept_checkpoint(tmp_path, capsys):
    import json

    import torch

    from marlcc.trainer import cli

    run = tmp_path / "run"
    assert cli.main(["train", "--scenario", "testbed", "--num-envs", "4", "--num-steps", "16", "--seed", "5",
                     "--env", "horizon_s=1.0", "--run-dir", str(run), "--quiet", "--update-epochs", "1",
                     "--budget", "192", "--eval-every", "1", "--eval-episodes", "2", "--checkpoint-every", "1",
                     "--keep-checkpoints", "--no-tensorboard"]) == 0
    code = cli.main(["select", "--run-dir", str(run), "--top", "2", "--episodes", "2", "--seed", "77"])
    report = json.loads((run / "selection.json").read_text())
    assert len(report["candidates"]) == min(2, len(cli.clean_validations(run / "progress.csv")))
    best = cli.selected(report["candidates"])
    assert code == (0 if best else 1)
    if best:
        chosen = torch.load(run / "checkpoint_selected.pt", weights_only=False)
        assert chosen["iteration"] == best["iteration"] and "selected iteration" in capsys.readouterr().out
    for kept in run.glob("checkpoint_it*.pt"):
        kept.unlink()
    with pytest.raises(SystemExit, match="no kept checkpoint"):
        cli.main(["select", "--run-dir", str(run)])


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
    assert cli.main([*base, "--budget", "128", "--resume", "--eval-every", "1", "--eval-episodes", "2"]) == 0
    rows = list(csv.DictReader((run / "progress.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [1, 2] and int(rows[-1]["global_step"]) == 128
    assert rows[0]["eval_return"] == "" and float(rows[1]["eval_return"]) != 0.0  # evaluated after resuming
    assert (run / "checkpoint_best.pt").exists() == (rows[1]["eval_collision_free"] == "2")
    png = tmp_path / "curves.png"
    assert cli.main(["plot", str(run / "progress.csv"), "--metric", "eval_return", "--out", str(png),
                     "--reference", "testbed:CACC=1.5", "--reference", "testbed:CACC 0.45 s=2.0",
                     "--ylim", "-5", "5"]) == 0 and png.stat().st_size > 0
    with pytest.raises(SystemExit, match="SCENARIO:LABEL=VALUE"):
        cli.main(["plot", str(run / "progress.csv"), "--out", str(png), "--reference", "CACC"])
    assert any((run / "tb").iterdir())
    onnx_path = tmp_path / "policy.onnx"
    assert cli.main(["export", "--checkpoint", str(run / "checkpoint.pt"), "--out", str(onnx_path),
                     "--check", "1000"]) == 0
    import onnx

    from marlcc.shared import policy_meta

    meta = {p.key: p.value for p in onnx.load(str(onnx_path)).metadata_props}
    training = json.loads(meta[policy_meta.TRAINING])
    assert training["pretraining"] == "none" and training["init_from"] == "none"
    assert training["frames"] == 128 and training["algorithm"] == "marlcc" and training["credit"].startswith("shapley")
    assert training["stagger_starts"] is False  # the default: every env starts at once
    report_path = tmp_path / "eval.json"
    assert cli.main(["evaluate", "--onnx", str(onnx_path), "--episodes", "2", "--num-envs", "2",
                     "--env", "horizon_s=1.0", "--comm", "loss=0.2", "--json", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert report["scenario"] == "testbed" and report["aggregate"]["episodes"] == 2 and report["comm"] == {"loss": 0.2}
    assert report["episodes"][0]["spacing_error_rms_m"] is not None
    assert "collision-free" in capsys.readouterr().out
    assert cli.main(["evaluate", "--checkpoint", str(run / "checkpoint.pt"), "--stochastic", "--episodes", "2",
                     "--num-envs", "2", "--env", "horizon_s=1.0"]) == 0
    assert "(stochastic: the training noise)" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="--stochastic .* give --checkpoint"):
        cli.main(["evaluate", "--onnx", str(onnx_path), "--stochastic", "--episodes", "2"])


def test_the_exploration_schedule_lowers_the_noise_the_learner_samples_with():
    """--final-log-std: the upper log-std bound falls linearly from the initial log-std to the final value over
    the budget; the learner's rollouts sample with it and report it; without it the bounds are the configured."""
    args = small_args(init_log_std=-2.0, final_log_std=-4.0)  # 12 iterations
    assert ppo.log_std_bounds_at(args, 0) == (-5.0, -2.0)
    assert ppo.log_std_bounds_at(args, 6) == pytest.approx((-5.0, -3.0))
    assert ppo.log_std_bounds_at(args, 12) == pytest.approx((-5.0, -4.0))
    assert ppo.log_std_bounds_at(args, 20) == pytest.approx((-5.0, -4.0))  # a resumed run past the budget stays
    assert ppo.log_std_bounds_at(small_args(), 6) == (-5.0, 0.0)
    with pytest.raises(ValueError, match="below the lower log-std bound"):
        small_args(final_log_std=-6.0)
    learner = ppo.Learner(small_args(init_log_std=-2.0, final_log_std=-4.0), env=LinePlatoon(seed=3))
    stds = [learner.iterate()["policy_std"] for _ in range(7)]
    assert stds[0] == pytest.approx(math.exp(-2.0), rel=0.05)  # the learned log-std starts at -2.0: not capped
    assert stds[6] == pytest.approx(math.exp(-2.0 - 2.0 * 6 / 12), rel=1e-6)  # capped at -3.0 after 6 of 12
    assert learner.provenance()["final_log_std"] == -4.0


def test_the_noisy_policy_holds_the_actors_own_noise_for_the_hold_steps():
    """`evaluate --stochastic`: mean + std x noise, the noise held for `hold_steps` calls, seeded."""
    torch.manual_seed(0)
    actor = ppo.Actor(6, 2, init_log_std=-1.0, learn_lateral=False)
    scale = torch.tensor([2.0, 1.0])
    obs = torch.randn(3, 6)
    noisy = evaluate.noisy_actor_policy(actor, scale, hold_steps=3, seed=4)
    offsets = [(noisy(obs) - evaluate.actor_policy(actor, scale)(obs)) for _ in range(4)]
    assert torch.equal(offsets[0], offsets[1]) and torch.equal(offsets[1], offsets[2])
    assert not torch.allclose(offsets[2], offsets[3])
    assert torch.all(offsets[0][..., 1] == 0.0)  # the lateral channel is not learned: no noise on it
    std = math.exp(-1.0) * 2.0  # the actor's std, in physical units
    assert 0.05 * std < float(offsets[0][..., 0].abs().mean()) < 3.0 * std
    again = evaluate.noisy_actor_policy(actor, scale, hold_steps=3, seed=4)
    assert torch.equal(again(obs) - evaluate.actor_policy(actor, scale)(obs), offsets[0])  # the same seed, the same
    with pytest.raises(ValueError, match="hold_steps"):
        evaluate.noisy_actor_policy(actor, scale, hold_steps=0, seed=4)


@pytest.mark.slow
def test_imitation_pretraining_copies_the_controller():
    """DAgger on the real simulator: afterwards the actor's mean is close to CACC's actions, before it was not."""
    torch.set_num_threads(1)
    args = small_args(scenario="testbed", algorithm="mappo", num_envs=4, num_steps=16, total_env_steps=4 * 16 * 20,
                      pretrain_controller="cacc", pretrain_steps=40, pretrain_rounds=2, pretrain_epochs=100,
                      env_kwargs={"human_fraction": 0.0, "horizon_s": 5.0})
    learner = ppo.Learner(args)
    obs, targets, _ = imitation.drive_and_label(learner, drive_with_actor=False)
    with torch.no_grad():
        before = ((learner.agent.actor.mean(obs) - targets) ** 2).mean().item()
    stats = imitation.pretrain(learner)
    with torch.no_grad():
        after = ((learner.agent.actor.mean(obs) - targets) ** 2).mean().item()
    assert learner.pretrained and stats["imitation_samples"] == 2 * 40 * 4 * 5  # rounds, steps, envs, cars
    assert after < 0.75 * before, (before, after)  # on held-out states (label noise from the beliefs stays)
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
        obs, targets, _ = imitation.drive_and_label(learner, drive_with_actor=False)
        with torch.no_grad():
            return ((learner.agent.actor.mean(obs) - targets) ** 2).sum(-1).mean().item()

    # (bc_coef 5 gave 0.25x until the trainer's filter became the car's; its free actor now starts nearer CACC's
    # labels, 0.051 against 0.131, and 5 gave 0.94x; 20 gives 0.30x)
    free, regularized = distance(0.0), distance(20.0)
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


def test_the_stored_mask_is_the_mask_of_its_own_step_across_resets():
    """The env updates its learning mask in place on resets: each stored step keeps its own (humans are False)."""
    torch.set_num_threads(1)
    args = small_args(scenario="testbed", algorithm="mappo", num_envs=4, num_steps=45, total_env_steps=4 * 45,
                      env_kwargs={"human_fraction": 0.4, "horizon_s": 1.0})
    learner = ppo.Learner(args)
    rollout, _ = learner.collect()
    assert rollout.dones.sum() >= 8  # two resets of every env within the rollout
    n = learner.env.num_agents
    human = rollout.state[..., :-1].reshape(*rollout.state.shape[:2], n, -1)[..., 7] > 0.5  # global_state layout
    assert torch.equal(rollout.mask, ~human)
    assert not all(torch.equal(rollout.mask[t], rollout.mask[0]) for t in range(45))  # the humans changed


def test_staggered_starts_put_the_envs_out_of_phase_and_leave_the_cut_episodes_out():
    """Every env starting at once would be at the same time of its episode in every rollout: the first episodes
    are cut at (e + 1) / E of the horizon (truncations, bootstrapped), and only whole episodes are counted."""
    torch.set_num_threads(1)

    def first_ends(stagger: bool) -> tuple[list[int], int, int]:
        args = small_args(scenario="testbed", algorithm="mappo", num_envs=4, num_steps=50, total_env_steps=4 * 50,
                          stagger_starts=stagger, env_kwargs={"human_fraction": 0.0, "horizon_s": 1.0})
        learner = ppo.Learner(args)
        rollout, _ = learner.collect()
        done = rollout.dones.reshape(50, 4) > 0.5
        firsts = [int(done[:, e].nonzero()[0]) for e in range(4)]
        return firsts, int(done.sum()), len(learner.episode_returns)

    firsts, ended, counted = first_ends(True)
    assert sorted(firsts) == [4, 9, 14, 19]  # cut after 5, 10, 15, 20 of the horizon's 20 steps
    assert counted == ended - 4  # every env's first episode is left out of the statistics (one ran it whole)
    firsts, ended, counted = first_ends(False)
    assert firsts == [19, 19, 19, 19] and counted == ended


def test_stagger_refuses_fractions_outside_the_horizon():
    from marlcc.trainer.sim.env import FleetEnv, SimConfig

    env = FleetEnv("testbed", SimConfig(num_envs=2, seed=0))
    for bad in ([0.0, 0.5], [0.5, 1.5], [0.5]):
        with pytest.raises(ValueError, match="fractions in"):
            env.stagger(torch.tensor(bad))


def test_a_policy_that_does_not_learn_the_lateral_channel_never_moves_it():
    """--no-learn-lateral: the env gets 0 on the lateral channel (the assist keeps the lane), the learned channel
    still trains, the log-probability ignores the lateral channel, and the checkpoint's actor does the same."""

    class Recording(LinePlatoon):
        lateral: list[torch.Tensor] = []

        def step(self, actions):
            self.lateral.append(actions[..., 1].clone())
            return super().step(actions)

    env = Recording(seed=5)
    learner = ppo.Learner(small_args(learn_lateral=False, total_env_steps=16 * 40 * 2), env=env)
    before = learner.agent.actor.net[-1].weight.detach().clone()
    learner.iterate()
    assert all(torch.equal(a, torch.zeros_like(a)) for a in env.lateral) and len(env.lateral) == 40
    assert not torch.equal(before[0], learner.agent.actor.net[-1].weight[0])  # the longitudinal head learns
    actor = ppo.actor_from_checkpoint(learner.state_dict())
    obs = torch.randn(9, 6)
    assert torch.equal(actor(obs)[..., 1], torch.zeros(9)) and torch.equal(actor(obs), learner.agent.actor(obs))
    dist = actor.dist(obs)
    a = dist.sample()
    moved = a.clone()
    moved[..., 1] += 3.0
    assert torch.equal(actor.log_prob(dist, a), actor.log_prob(dist, moved))
    full = ppo.Actor(6, 2)
    assert full.learned.tolist() == [1.0, 1.0]


def test_run_labels_tell_the_credit_variants_apart(tmp_path):
    """`marlcc-train plot` pools seeds by label: MARL-CC's upstream credit and its ablations are their own lines."""
    import json

    from marlcc.trainer import plots

    labels = []
    for name, extra in (("a", {}), ("b", {"upstream_credit": 4}), ("c", {"no_shapley": True})):
        (tmp_path / name).mkdir()
        (tmp_path / name / "args.json").write_text(json.dumps({"scenario": "ring", "algorithm": "marlcc", **extra}))
        labels.append(plots.run_label(tmp_path / name / "progress.csv"))
    assert labels == ["ring marlcc", "ring marlcc upstream-4", "ring marlcc no-shapley"]
