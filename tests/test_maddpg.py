"""MADDPG (trainer/algos/maddpg.py): OU noise, the replay, soft updates, the critic's input, a learning step on a
fixed batch, iterations on the testbed, checkpoints, and `marlcc-train train --algorithm maddpg` through export."""

import csv
import json
import math

import pytest
import torch
from test_learner import LinePlatoon

from marlcc.trainer import cli
from marlcc.trainer.algos import maddpg, make_learner, ppo
from marlcc.trainer.env_api import StepResult

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def small_args(**kw) -> ppo.Args:
    base = dict(scenario="line", algorithm="maddpg", seed=3, num_envs=16, num_steps=40, total_env_steps=16 * 40 * 4,
                anneal_lr=False, maddpg_hidden=(64, 64), maddpg_replay_size=2000, maddpg_batch_size=64,
                maddpg_updates=4, maddpg_learning_starts=0)
    base.update(kw)
    return ppo.Args(**base)


def test_ou_noise_settles_at_its_stationary_std_and_resets():
    theta, sigma = 0.15, 0.2
    noise = maddpg.OUNoise((2000, 3, 2), theta, sigma, torch.Generator().manual_seed(0))
    for _ in range(150):  # (1 - theta)^150 ~ 3e-11 of the start is left
        before = noise.sample().clone()
    after = noise.sample().clone()
    expected = sigma / math.sqrt(2 * theta - theta**2)  # 0.38: discrete-time OU with dt = 1
    assert after.std().item() == pytest.approx(expected, rel=0.03)
    lag1 = torch.corrcoef(torch.stack([before.flatten(), after.flatten()]))[0, 1].item()
    assert lag1 == pytest.approx(1 - theta, abs=0.03)  # correlated in time, not white noise of that size
    done = torch.zeros(2000, dtype=torch.bool)
    done[:1000] = True
    noise.reset(done)
    assert (noise.state[:1000] == 0).all() and torch.equal(noise.state[1000:], after[1000:])


def test_the_replay_wraps_around_keeping_the_newest_frames():
    N, obs_dim, S, A = 3, 4, 5, 2
    replay = maddpg.Replay(10, N, obs_dim, S, A)
    for step in range(3):  # 12 frames of 4 envs into 10 slots: frames 0 and 1 are overwritten
        frame = torch.arange(4.0) + 4 * step
        per_agent = frame.view(4, 1, 1).expand(4, N, obs_dim)
        replay.add(obs=per_agent, next_obs=per_agent + 0.5,
                   state=frame.view(4, 1).expand(4, S), next_state=frame.view(4, 1).expand(4, S),
                   action=torch.zeros(4, N, A), reward=frame.view(4, 1).expand(4, N),
                   terminal=torch.zeros(4, dtype=torch.bool), mask=torch.ones(4, N, dtype=torch.bool))
    assert replay.size == 10 and replay.ptr == 2
    assert sorted(replay.data["state"][:, 0].tolist()) == list(map(float, range(2, 12)))
    batch = replay.sample(500, torch.Generator().manual_seed(0))
    assert batch["obs"].dtype == torch.float32 and replay.data["obs"].dtype == torch.float16
    assert set(batch["state"][:, 0].tolist()) == set(map(float, range(2, 12)))
    assert torch.equal(batch["obs"][:, 0, 0], batch["state"][:, 0])  # one frame's fields stay together
    assert torch.equal(batch["next_obs"][:, 0, 0], batch["state"][:, 0] + 0.5)
    assert replay.nbytes == 10 * maddpg.Replay.frame_bytes(N, obs_dim, S, A)


def test_the_replay_memory_the_help_states_is_the_buffers():
    """The figures of --maddpg-replay-size's help and the module's table are `Replay.frame_bytes` at 5e5 frames."""
    doc = cli._field_docs(ppo.Args)["maddpg_replay_size"]
    capacity = ppo.Args().maddpg_replay_size
    for n in (5, 10, 22):  # testbed (5 cars by default, 10), ring
        for obs_bytes in (2, 4):
            figure = f"{maddpg.Replay.frame_bytes(n, 46, 9 * n + 1, 2, obs_bytes) * capacity / 1e9:.2f}"
            assert figure in doc and f"{figure} GB" in maddpg.__doc__, (n, obs_bytes, figure)


def test_soft_update_moves_the_target_a_tau_share_towards_the_source():
    torch.manual_seed(0)
    source, target = maddpg.Critic(3, 4, 2, 2, (8,)), maddpg.Critic(3, 4, 2, 2, (8,))
    source.obs_norm.update(torch.randn(50, 4) * 3.0 + 1.0)
    before = [p.detach().clone() for p in target.parameters()]
    maddpg.soft_update(target, source, 0.25)
    for b, t, s in zip(before, target.parameters(), source.parameters(), strict=True):
        assert torch.allclose(t, 0.75 * b + 0.25 * s)
    assert torch.equal(target.obs_norm.mean, source.obs_norm.mean) and torch.equal(target.obs_norm.var,
                                                                                   source.obs_norm.var)
    maddpg.soft_update(target, source, 1.0)
    assert all(torch.equal(t, s) for t, s in zip(target.parameters(), source.parameters(), strict=True))


def test_a_time_limit_bootstraps_from_the_last_observation_and_a_collision_ends_the_return():
    E, N, obs_dim, S = 3, 2, 4, 5
    obs, final = torch.zeros(E, N, obs_dim), torch.ones(E, N, obs_dim)
    done = torch.tensor([True, True, False])
    info = {"truncated": torch.tensor([True, False, False]), "final_obs": final, "final_state": torch.ones(E, S)}
    result = StepResult(obs, torch.zeros(E, S), torch.zeros(E, N), torch.zeros(E), done, info)
    next_obs, next_state, terminal = maddpg.transition_end(result)
    assert terminal.tolist() == [False, True, False]  # env 0: time limit, env 1: collision, env 2: running
    assert (next_obs[:2] == 1).all() and (next_obs[2] == 0).all() and next_state[:, 0].tolist() == [1.0, 1.0, 0.0]
    bare = StepResult(obs, torch.zeros(E, S), torch.zeros(E, N), torch.zeros(E), done, {})
    assert maddpg.transition_end(bare)[2].tolist() == [True, True, False]  # no final_obs: every done is terminal


def test_the_critic_sees_zero_for_the_actions_of_agents_that_do_not_learn():
    torch.manual_seed(0)
    N, A = 4, 2
    critic = maddpg.Critic(6, 5, N, A, (16,))
    B = 8
    state, obs, agent = torch.randn(B, 6), torch.randn(B, 5), torch.randint(N, (B,))
    joint = torch.rand(B, N, A) * 2 - 1
    mask = torch.tensor([True, False, True, False]).expand(B, N)
    x = critic.inputs(state, obs, agent, joint, mask)
    actions = x[:, -N * A:].view(B, N, A)
    assert (actions[:, [1, 3]] == 0).all() and torch.equal(actions[:, [0, 2]], joint[:, [0, 2]])
    assert torch.equal(x[:, 11:11 + N], torch.nn.functional.one_hot(agent, N).float())
    moved_human, moved_learner = joint.clone(), joint.clone()
    moved_human[:, 1] += 0.5
    moved_learner[:, 2] = -moved_learner[:, 2]
    with torch.no_grad():
        q = critic(state, obs, agent, joint, mask)
        assert torch.equal(critic(state, obs, agent, moved_human, mask), q)
        assert not torch.allclose(critic(state, obs, agent, moved_learner, mask), q)


def test_rollouts_store_the_joint_action_with_the_humans_zeroed_and_no_lateral_when_it_is_not_learned():
    class Recording(LinePlatoon):
        sent: list[torch.Tensor] = []

        def step(self, actions):
            self.sent.append(actions.clone())
            return super().step(actions)

    env = Recording(num_envs=4, seed=2)
    env.learning_mask[:, 1] = False
    learner = maddpg.Learner(small_args(num_envs=4, num_steps=10, total_env_steps=80, learn_lateral=False), env=env)
    learner.collect()
    data, n = learner.replay.data, learner.replay.size
    assert n == 40 and (data["action"][:n, 1] == 0).all() and (data["action"][:n, [0, 2], 0] != 0).all()
    assert torch.equal(data["mask"][:n], env.learning_mask.expand(10, 4, 3).reshape(40, 3))
    assert all((a[..., 1] == 0).all() for a in env.sent)  # the actor's lateral channel: no mean, no noise


def _policy_q(learner: maddpg.Learner, batch: dict[str, torch.Tensor]) -> float:
    """The critic's mean Q of each learning sample with the agent's own action replaced by the actor's."""
    rows, agents = batch["mask"].nonzero(as_tuple=True)
    joint = batch["action"][rows].clone()
    with torch.no_grad():
        joint[torch.arange(rows.numel()), agents] = learner.agent.actor(batch["obs"][rows, agents])
        return learner.agent.critic(batch["state"][rows], batch["obs"][rows, agents], agents, joint,
                                    batch["mask"][rows]).mean().item()


def test_gradient_steps_on_a_fixed_batch_fit_the_critic_and_raise_the_actors_q():
    torch.manual_seed(0)
    env = LinePlatoon(num_envs=16, seed=1)
    env.learning_mask[:, 2] = False
    learner = maddpg.Learner(small_args(maddpg_actor_lr=1e-3), env=env)
    learner.collect()
    learner.collect()
    batch = learner.replay.sample(128, learner.generator)
    learner.optimizer.param_groups[0]["lr"] = 0.0  # first the critic alone
    losses = [learner.update(batch)["critic_loss"] for _ in range(150)]
    assert losses[-1] < 0.3 * losses[0], (losses[0], losses[-1])
    learner.optimizer.param_groups[0]["lr"] = 1e-3  # then the actor alone, against the fitted critic
    learner.critic_optimizer.param_groups[0]["lr"] = 0.0
    before = _policy_q(learner, batch)
    steps = [learner.update(batch) for _ in range(40)]
    after = _policy_q(learner, batch)
    assert after > before + 0.05 * abs(before), (before, after)
    assert steps[0]["actor_loss"] == pytest.approx(-before, rel=1e-5)  # the loss is -Q with the own action replaced


def test_iterations_on_the_testbed_and_a_checkpoint_round_trip():
    args = small_args(scenario="testbed", num_envs=4, num_steps=8, total_env_steps=4 * 8 * 4, maddpg_hidden=(32, 32),
                      maddpg_replay_size=1000, maddpg_batch_size=16, maddpg_updates=2, maddpg_learning_starts=64,
                      env_kwargs={"horizon_s": 1.0})
    assert args.run_name == "testbed_maddpg_s3"
    learner = make_learner(args)
    assert isinstance(learner, maddpg.Learner) and learner.agent.actor.safety is not None
    steps = []
    for it in range(1, 4):
        stats = learner.iterate()
        assert stats["iteration"] == it and stats["global_step"] == it * args.frames_per_iteration
        steps.append(stats["gradient_steps"])
    assert steps == [0, 2, 2]  # learning starts once the replay holds 64 frames
    assert all(math.isfinite(stats[k]) for k in ("critic_loss", "actor_loss", "q_mean", "frames_per_s"))
    assert stats["episodes"] >= 1 and math.isfinite(stats["episode_return"])  # 1 s episodes: 20 steps
    ckpt = learner.state_dict()
    assert any(k.startswith("target_critic.") for k in ckpt["agent"]) and ckpt["provenance"]["algorithm"] == "maddpg"
    fresh = make_learner(args)
    fresh.load_state_dict(ckpt)
    assert fresh.iteration == 3 and fresh.global_step == learner.global_step and fresh.replay.size == 0
    obs = learner._next.obs
    with torch.no_grad():
        assert torch.equal(fresh.agent.actor(obs), learner.agent.actor(obs))
        # (the rebuilt safety layer's settings passed through its float32 buffer: equal to rounding)
        assert torch.allclose(ppo.actor_from_checkpoint(ckpt)(obs), learner.agent.actor(obs), atol=1e-6)
    for pa, pb in zip(learner.agent.parameters(), fresh.agent.parameters(), strict=True):
        assert torch.equal(pa, pb)
    assert not learner.done
    learner.iterate()
    assert learner.done


def test_init_from_a_ppo_checkpoint_starts_from_its_actor():
    source = ppo.Learner(ppo.Args(scenario="line", algorithm="mappo", num_envs=4, num_steps=10, total_env_steps=40,
                                  update_epochs=1, num_minibatches=1), env=LinePlatoon(num_envs=4))
    source.iterate()
    tuned = maddpg.Learner(small_args(num_envs=4), env=LinePlatoon(num_envs=4))
    tuned.init_from(source.state_dict(), source="ppo.pt")
    obs = torch.randn(9, 6)
    with torch.no_grad():
        assert torch.equal(tuned.agent.actor(obs), source.agent.actor(obs))
        assert torch.equal(tuned.agent.target_actor(obs), source.agent.actor(obs))
    assert tuned.provenance()["init_from"] == "ppo.pt"


def test_bad_maddpg_args_are_refused_with_a_reason():
    for kw, match in (({"pretrain_controller": "cacc"}, "PPO's imitation"), ({"continuing": True}, "episodic"),
                      ({"maddpg_replay_size": 8}, "less than one vector step"),
                      ({"maddpg_learning_starts": 3000}, "never take a gradient step"),
                      ({"maddpg_tau": 0.0}, "maddpg_tau"), ({"maddpg_ou_theta": 2.0}, "theta"),
                      ({"maddpg_batch_size": 0}, "maddpg_batch_size"),
                      ({"no_shapley": True}, "ablation of marlcc"), ({"upstream_credit": 2}, "credit of marlcc")):
        with pytest.raises(ValueError, match=match):
            small_args(**kw)
    with pytest.raises(ValueError, match="not 'mappo'"):
        maddpg.Learner(small_args(algorithm="mappo"), env=LinePlatoon())
    assert isinstance(make_learner(small_args(algorithm="ippo"), env=LinePlatoon()), ppo.Learner)


def test_cli_train_resume_export_evaluate_maddpg(tmp_path, capsys):
    """`marlcc-train train --algorithm maddpg` on the testbed, tiny, resumed with a periodic evaluation, then
    exported to ONNX (checked against torch) and evaluated from its checkpoint."""
    import onnx

    from marlcc.shared import policy_meta

    run = tmp_path / "run"
    base = ["train", "--scenario", "testbed", "--algorithm", "maddpg", "--num-envs", "4", "--num-steps", "16",
            "--seed", "5", "--env", "horizon_s=1.0", "--run-dir", str(run), "--quiet", "--no-tensorboard",
            "--maddpg-hidden", "32", "32", "--maddpg-replay-size", "1000", "--maddpg-batch-size", "16",
            "--maddpg-updates", "2", "--maddpg-learning-starts", "32"]
    assert cli.main([*base, "--budget", "64"]) == 0
    first = torch.load(run / "checkpoint.pt", weights_only=False)
    assert cli.main([*base, "--budget", "128", "--resume", "--eval-every", "1", "--eval-episodes", "2"]) == 0
    rows = list(csv.DictReader((run / "progress.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [1, 2] and int(rows[-1]["global_step"]) == 128
    assert rows[0]["eval_return"] == "" and math.isfinite(float(rows[1]["eval_return"]))
    resumed = torch.load(run / "checkpoint.pt", weights_only=False)
    key = "actor.net.0.weight"  # the refilled replay reached learning_starts again: the actor moved
    assert not torch.equal(first["agent"][key], resumed["agent"][key])
    assert json.loads((run / "args.json").read_text())["maddpg_hidden"] == [32, 32]
    onnx_path = tmp_path / "policy.onnx"
    assert cli.main(["export", "--checkpoint", str(run / "checkpoint.pt"), "--out", str(onnx_path),
                     "--check", "1000"]) == 0
    meta = {p.key: p.value for p in onnx.load(str(onnx_path)).metadata_props}
    training = json.loads(meta[policy_meta.TRAINING])
    assert meta[policy_meta.ALGORITHM] == "maddpg" and training["algorithm"] == "maddpg" and training["frames"] == 128
    assert cli.main(["evaluate", "--checkpoint", str(run / "checkpoint.pt"), "--episodes", "2", "--num-envs", "2",
                     "--env", "horizon_s=1.0"]) == 0
    assert "collision-free" in capsys.readouterr().out
