"""MADDPG (Lowe et al. 2017) on the batched fleet simulator: the paper's off-policy baseline, with the same
`Learner` interface as `ppo.Learner` (so `marlcc-train train`, its periodic evaluation, checkpoints, `--resume`,
`evaluate --checkpoint` and `export` take it unchanged).

Reads top to bottom in the order it runs: `OUNoise` (exploration) -> `Replay` (the transitions) -> `Critic` and
`Agent` (actor, critic and their targets) -> `Learner` (`iterate()` = `num_steps` vector steps into the replay and
`maddpg_updates` gradient steps on it).

* Actor: a `ppo.Actor` shared by the agents, so checkpoints hold `actor.*` and `ppo.actor_from_checkpoint` and the
  ONNX export read them as PPO's. Its tanh mean is MADDPG's deterministic policy mu(o_i) (its log_std is unused);
  the action sent to the env is `actor.constrain(o, mu(o) + OU noise) * action_scale`, through the safety layer of
  `ppo.make_safety_layer`, as PPO's rollouts do; a channel the policy does not learn (`--no-learn-lateral`) gets
  no noise and stays 0 before the safety layer.
* Critic: one network shared by the agents (parameter sharing), Q_i(s, o_i, i, a): the global state, agent i's own
  observation, its index (one-hot: which slot of the joint action is its own) and the joint action the env
  applied (after the safety layer, in [-1, 1] units), in which the actions of agents that do not learn (humans,
  the scripted leader: `env.learning_mask` False) are zero, as in `ppo.joint_actions`.
* Reward: each learning agent's own local reward `result.reward[..., i]` (MADDPG's per-agent reward, IPPO's
  signal), not the team reward: the centralized critic sees the others' actions, so agent i's Q still accounts
  for how they move its own reward, and each car is credited with what happens to it.
* Targets: y_i = r_i + gamma (1 - terminal) Q'_i(s', o'_i, i, mu'(o'_1..N)). Episodic as PPO's default: a
  collision (done and not truncated) ends the return; the time limit bootstraps from the true last observation
  and state (`info["final_obs"]`, `info["final_state"]`), not from the next episode's first. The learning mask
  of the next step is the step's own (humans change only at resets, and the last observation is the ended
  episode's).
* Actor update: gradient ascent on Q_i(s, o_i, i, a_1..mu(o_i)..a_N) through agent i's own action only, the other
  agents' actions from the replay (MADDPG's), over the learning agents' samples. Targets follow by soft updates
  (`maddpg_tau`); Adam, gradients clipped at `max_grad_norm`, `gamma` from `ppo.Args`.
* Replay: preallocated, `maddpg_replay_size` frames (a frame: one env's step, all agents), oldest overwritten.
  Observations are stored as float16 (features are O(1) by the layout's scales; the rounding is below 2e-3 on a
  testbed rollout, far inside the belief noise); states, actions and rewards as float32. At the default 5e5
  frames (`Replay.frame_bytes`; obs 46, state 9 N + 1, action 2):

  | scenario          | N  | float16 observations | all float32 |
  | ----------------- | -- | -------------------- | ----------- |
  | testbed (default) | 5  | 0.68 GB              | 1.14 GB     |
  | testbed           | 10 | 1.35 GB              | 2.27 GB     |
  | ring (default)    | 22 | 2.96 GB              | 4.99 GB     |

  The replay is not saved in checkpoints (it would be GBs): `--resume` continues networks, optimizers, counters
  and random streams, refills the replay from fresh episodes and waits `maddpg_learning_starts` frames again.
* Updates per iteration: `maddpg_updates` (16) gradient steps of `maddpg_batch_size` (256) frames per iteration of
  64 envs x 64 steps: one step per 256 collected frames, each frame sampled about once on average. On the testbed
  (one thread, 2-core machine) a gradient step takes 45-55 ms (slower as the replay fills) and a vector step of
  64 envs ~30 ms: updates take 0.7-0.9 s of a 2.5-3.1 s iteration.

The observation normalizers (the actor's, exported with it, and the critic's) move once per iteration, on that
iteration's observations, before its gradient steps; the targets copy their statistics.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict
from typing import Any

import torch
from torch import nn

from marlcc.trainer.algos import ppo
from marlcc.trainer.env_api import StepResult, VecEnv


class OUNoise:
    """Ornstein-Uhlenbeck noise per (env, agent, action) in discrete time (dt = 1): x <- x - theta x + sigma eps,
    eps ~ N(0, 1), which settles at the standard deviation sigma / sqrt(2 theta - theta^2); reset to 0 at the
    start of an env's episode."""

    def __init__(self, shape: tuple[int, ...], theta: float, sigma: float, generator: torch.Generator,
                 device: torch.device | str = "cpu") -> None:
        self.theta, self.sigma, self.generator = theta, sigma, generator
        self.state = torch.zeros(shape, device=device)
        """[E, N, A]"""

    def sample(self) -> torch.Tensor:
        eps = torch.randn(self.state.shape, generator=self.generator, device=self.state.device)
        self.state = (1.0 - self.theta) * self.state + self.sigma * eps
        return self.state

    def reset(self, done: torch.Tensor) -> None:
        """Zero the noise of the envs whose episode ended (done [E] bool)."""
        self.state = torch.where(done.view(-1, *(1,) * (self.state.dim() - 1)), torch.zeros_like(self.state),
                                 self.state)


class Replay:
    """Preallocated ring of the newest `capacity` frames; each frame [N, ...] per agent unless stated:

    obs, next_obs [N, O] float16 (next_obs: the true last observation where the episode ended); state, next_state
    [S]; action [N, A] the applied joint action in [-1, 1] units (zero for non-learners); reward [N] local rewards;
    terminal [] bool (a collision: no bootstrap); mask [N] bool the learning agents."""

    OBS_DTYPE = torch.float16

    def __init__(self, capacity: int, num_agents: int, obs_dim: int, state_dim: int, action_dim: int,
                 device: torch.device | str = "cpu") -> None:
        C, N = capacity, num_agents
        f32 = {"dtype": torch.float32, "device": device}
        self.data = {
            "obs": torch.empty(C, N, obs_dim, dtype=self.OBS_DTYPE, device=device),
            "next_obs": torch.empty(C, N, obs_dim, dtype=self.OBS_DTYPE, device=device),
            "state": torch.empty(C, state_dim, **f32),
            "next_state": torch.empty(C, state_dim, **f32),
            "action": torch.empty(C, N, action_dim, **f32),
            "reward": torch.empty(C, N, **f32),
            "terminal": torch.empty(C, dtype=torch.bool, device=device),
            "mask": torch.empty(C, N, dtype=torch.bool, device=device),
        }
        self.capacity, self.size, self.ptr = C, 0, 0

    @staticmethod
    def frame_bytes(num_agents: int, obs_dim: int, state_dim: int, action_dim: int, obs_bytes: int = 2) -> int:
        """Bytes per frame (obs_bytes 2: float16 observations, 4: float32)."""
        N = num_agents
        return 2 * N * obs_dim * obs_bytes + 2 * state_dim * 4 + N * action_dim * 4 + N * 4 + 1 + N

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.data.values())

    def add(self, **frames: torch.Tensor) -> None:
        """Write one vector step: every field of `data`, [E, ...] (E <= capacity), over the oldest frames."""
        E = frames["obs"].shape[0]
        idx = (self.ptr + torch.arange(E, device=frames["obs"].device)) % self.capacity
        for key, store in self.data.items():
            store[idx] = frames[key].to(store.dtype)
        self.ptr = (self.ptr + E) % self.capacity
        self.size = min(self.size + E, self.capacity)

    def sample(self, batch: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        """`batch` frames drawn uniformly with replacement, observations as float32."""
        idx = torch.randint(self.size, (batch,), generator=generator, device=generator.device)
        return {k: v[idx].float() if v.dtype == self.OBS_DTYPE else v[idx] for k, v in self.data.items()}


def transition_end(result: StepResult) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(next obs [E, N, O], next state [E, S], terminal [E] bool) of a step: where an episode ended, its true last
    observation and state (`info["final_obs"]`, `info["final_state"]`) and terminal unless the time limit ended
    it; elsewhere the next observation. Without `final_obs` and `truncated` every done is terminal."""
    done = result.done.bool()
    truncated = result.info.get("truncated")
    if truncated is None or "final_obs" not in result.info:
        return result.obs, result.state, done
    next_obs = torch.where(done.view(-1, 1, 1), result.info["final_obs"], result.obs)
    next_state = torch.where(done.view(-1, 1), result.info["final_state"], result.state)
    return next_obs, next_state, done & ~truncated.bool()


@torch.no_grad()
def copy_buffers(target: nn.Module, source: nn.Module) -> None:
    """The target takes the source's buffers (normalizer statistics): both see inputs on one scale."""
    for t, s in zip(target.buffers(), source.buffers(), strict=True):
        t.copy_(s)


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- target + tau (source - target) on the parameters; buffers copied (`copy_buffers`)."""
    for t, s in zip(target.parameters(), source.parameters(), strict=True):
        t.lerp_(s, tau)
    copy_buffers(target, source)


class Critic(nn.Module):
    """The centralized action-value critic shared by the agents: Q_i(s, o_i, i, a) of agent i's discounted local
    return (see the top), from the global state, its observation, its one-hot index and the joint action."""

    def __init__(self, state_dim: int, obs_dim: int, num_agents: int, action_dim: int,
                 hidden: tuple[int, ...] = (256, 256, 128)) -> None:
        super().__init__()
        self.num_agents = num_agents
        self.state_norm = ppo.RunningNorm(state_dim)
        self.obs_norm = ppo.RunningNorm(obs_dim)
        self.net = ppo.mlp(state_dim + obs_dim + num_agents + num_agents * action_dim, 1, out_std=1.0,
                           hidden=tuple(hidden))

    def inputs(self, state: torch.Tensor, obs: torch.Tensor, agent: torch.Tensor, joint: torch.Tensor,
               mask: torch.Tensor) -> torch.Tensor:
        """state [B, S], obs [B, O] (agent's), agent [B] long, joint [B, N, A], mask [B, N] -> the network's input
        [B, S + O + N + N A], with the actions of agents that do not learn zeroed."""
        one_hot = nn.functional.one_hot(agent, self.num_agents).to(state.dtype)
        actions = ppo.joint_actions(joint, mask).flatten(-2)
        return torch.cat([self.state_norm(state), self.obs_norm(obs), one_hot, actions], -1)

    def forward(self, state: torch.Tensor, obs: torch.Tensor, agent: torch.Tensor, joint: torch.Tensor,
                mask: torch.Tensor) -> torch.Tensor:
        """Q [B] (see `inputs`)."""
        return self.net(self.inputs(state, obs, agent, joint, mask)).squeeze(-1)


class Agent(nn.Module):
    """The shared deterministic actor (a `ppo.Actor`), the shared critic, and their target copies."""

    def __init__(self, obs_dim: int, state_dim: int, num_agents: int, action_dim: int,
                 hidden: tuple[int, ...] = (256, 256, 128), log_std_bounds: tuple[float, float] = (-5.0, 0.0),
                 safety: ppo.SafetyLayer | None = None, learn_lateral: bool = True) -> None:
        super().__init__()
        self.actor = ppo.Actor(obs_dim, action_dim, log_std_bounds=log_std_bounds, safety=safety,
                               learn_lateral=learn_lateral)
        self.critic = Critic(state_dim, obs_dim, num_agents, action_dim, hidden)
        self.target_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)


class Learner:
    """Owns the env, the agent, the replay and the optimizers; `iterate()` collects `num_steps` vector steps and
    takes `maddpg_updates` gradient steps (once the replay holds `maddpg_learning_starts` frames)."""

    def __init__(self, args: ppo.Args, env: VecEnv | None = None) -> None:
        if args.algorithm != "maddpg":
            raise ValueError(f"maddpg.Learner trains algorithm 'maddpg', not {args.algorithm!r} (ppo.Learner does)")
        self.args = args
        if args.torch_threads:
            torch.set_num_threads(args.torch_threads)
        torch.manual_seed(args.seed)
        self.device = torch.device(args.device)
        self.env = env if env is not None else ppo.make_env(args)
        e = self.env
        self.agent = Agent(e.obs_dim, e.state_dim, e.num_agents, e.action_dim, args.maddpg_hidden,
                           args.log_std_bounds, ppo.make_safety_layer(args, e), args.learn_lateral).to(self.device)
        actor_params = [p for n, p in self.agent.actor.named_parameters() if n != "log_std"]
        self.optimizer = torch.optim.Adam(actor_params, lr=args.maddpg_actor_lr)
        """the actor's"""
        self.critic_optimizer = torch.optim.Adam(self.agent.critic.parameters(), lr=args.maddpg_critic_lr)
        self.generator = torch.Generator(device=self.device).manual_seed(args.seed + 1)
        """OU noise and replay sampling"""
        self.replay = Replay(args.maddpg_replay_size, e.num_agents, e.obs_dim, e.state_dim, e.action_dim,
                             self.device)
        self.noise = OUNoise((e.num_envs, e.num_agents, e.action_dim), args.maddpg_ou_theta, args.maddpg_ou_sigma,
                             self.generator, self.device)
        self.iteration = 0
        self.global_step = 0
        self.episode_returns: list[float] = []
        """team returns of the episodes finished during the last iteration"""
        self.episode_infos: dict[str, list[float]] = {}
        """the env's `final_*` summaries of those episodes"""
        self._running_return = torch.zeros(e.num_envs, device=self.device)
        self._first_episode = torch.zeros(e.num_envs, dtype=torch.bool, device=self.device)
        """[E] PPO's staggered first episodes (ppo.Learner._track_episodes); MADDPG starts its envs together"""
        self._next = e.reset(seed=args.seed)
        self.init_source = "none"

    _track_episodes = ppo.Learner._track_episodes
    """PPO's episode bookkeeping (team returns and `final_*` summaries of the episodes that end)."""

    # -- one iteration ------------------------------------------------------------------------------
    @torch.no_grad()
    def collect(self) -> float:
        """`num_steps` vector steps with the actor's action plus OU noise, into the replay; the normalizers then
        take this iteration's observations. Returns the learners' mean local reward per step."""
        e, actor = self.env, self.agent.actor
        scale = e.action_scale.to(self.device)
        self.episode_returns, self.episode_infos = [], {}
        seen_obs, seen_state, rewards = [], [], []
        for _ in range(self.args.num_steps):
            obs, state = self._next.obs, self._next.state
            mask = e.learning_mask.to(self.device).bool().clone()  # a copy: the env resets its mask in place
            action = actor.constrain(obs, actor.mean(obs) + self.noise.sample() * actor.learned)
            result = e.step(action * scale)
            next_obs, next_state, terminal = transition_end(result)
            self.replay.add(obs=obs, next_obs=next_obs, state=state, next_state=next_state,
                            action=ppo.joint_actions(action, mask), reward=result.reward, terminal=terminal,
                            mask=mask)
            seen_obs.append(obs[mask])
            seen_state.append(state)
            rewards.append(result.reward[mask])
            self._track_episodes(result)
            self.noise.reset(result.done.bool())
            self._next = result
            self.global_step += e.num_envs
        learner_obs = torch.cat(seen_obs)
        actor.obs_norm.update(learner_obs)
        self.agent.critic.obs_norm.update(learner_obs)
        self.agent.critic.state_norm.update(torch.cat(seen_state))
        copy_buffers(self.agent.target_actor, actor)
        copy_buffers(self.agent.target_critic, self.agent.critic)
        reward = torch.cat(rewards)
        return reward.mean().item() if reward.numel() else float("nan")

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """One gradient step on a replay batch (`Replay.sample`): the critic towards the targets' bootstrap, the
        actor along the critic's gradient with respect to each learner's own action, then the soft updates."""
        a, agent = self.args, self.agent
        mask = batch["mask"]
        rows, agents = mask.nonzero(as_tuple=True)  # the learners' (frame, agent) samples
        if rows.numel() == 0:
            return {}
        state, obs, joint, joint_mask = batch["state"][rows], batch["obs"][rows, agents], batch["action"][rows], \
            mask[rows]
        with torch.no_grad():
            next_joint = agent.target_actor(batch["next_obs"])[rows]  # [M, N, A]: mu'(o'_j) of every agent j
            next_q = agent.target_critic(batch["next_state"][rows], batch["next_obs"][rows, agents], agents,
                                         next_joint, joint_mask)
            target = batch["reward"][rows, agents] + a.gamma * (~batch["terminal"][rows]).float() * next_q
        q = agent.critic(state, obs, agents, joint, joint_mask)
        critic_loss = 0.5 * ((q - target) ** 2).mean()
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        nn.utils.clip_grad_norm_(agent.critic.parameters(), a.max_grad_norm)
        self.critic_optimizer.step()

        own = nn.functional.one_hot(agents, joint.shape[1]).bool().unsqueeze(-1)  # [M, N, 1]
        policy_joint = torch.where(own, agent.actor(obs).unsqueeze(1), joint)  # the others' actions: the replay's
        agent.critic.requires_grad_(False)  # the actor's loss moves the actor only
        actor_loss = -agent.critic(state, obs, agents, policy_joint, joint_mask).mean()
        agent.critic.requires_grad_(True)
        self.optimizer.zero_grad()
        actor_loss.backward()
        nn.utils.clip_grad_norm_(self.optimizer.param_groups[0]["params"], a.max_grad_norm)
        self.optimizer.step()

        soft_update(agent.target_actor, agent.actor, a.maddpg_tau)
        soft_update(agent.target_critic, agent.critic, a.maddpg_tau)
        return {"critic_loss": critic_loss.item(), "actor_loss": actor_loss.item(), "q_mean": q.mean().item()}

    def iterate(self) -> dict[str, float]:
        """One collection and its gradient steps; returns the statistics."""
        a = self.args
        lr_frac = 1.0 - self.iteration / max(1, a.num_iterations) if a.anneal_lr else 1.0
        self.optimizer.param_groups[0]["lr"] = lr_frac * a.maddpg_actor_lr
        self.critic_optimizer.param_groups[0]["lr"] = lr_frac * a.maddpg_critic_lr
        t0 = time.perf_counter()
        mean_reward = self.collect()
        t1 = time.perf_counter()
        steps = []
        if self.replay.size >= a.maddpg_learning_starts:
            steps = [self.update(self.replay.sample(a.maddpg_batch_size, self.generator))
                     for _ in range(a.maddpg_updates)]
            steps = [s for s in steps if s]
        t2 = time.perf_counter()
        self.iteration += 1
        stats = {k: sum(s[k] for s in steps) / len(steps) if steps else float("nan")
                 for k in ("critic_loss", "actor_loss", "q_mean")}
        stats.update(ppo.iteration_stats(self, t1 - t0, t2 - t1), gradient_steps=len(steps),
                     replay_frames=self.replay.size, mean_step_reward=mean_reward)
        return stats

    @property
    def done(self) -> bool:
        return self.iteration >= self.args.num_iterations

    # -- checkpoints (the replay is not saved: see the top) ------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "args": asdict(self.args),
            "agent": self.agent.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "iteration": self.iteration,
            "global_step": self.global_step,
            "torch_rng": torch.get_rng_state(),
            "generator": self.generator.get_state(),
            "dims": self._dims(),
            "action_scale": self.env.action_scale.tolist(),
            "provenance": self.provenance(),
        }

    def _dims(self) -> dict[str, int]:
        return {"obs": self.env.obs_dim, "state": self.env.state_dim, "action": self.env.action_dim}

    def provenance(self) -> dict[str, Any]:
        """How this policy came about (exported into the model's metadata)."""
        a = self.args
        return {"algorithm": a.algorithm, "credit": "local reward (shared centralized Q-critic)", "seed": a.seed,
                "frames": self.global_step, "iterations": self.iteration, "scenario": a.scenario,
                "env_kwargs": dict(a.env_kwargs), "pretraining": "none", "init_from": self.init_source,
                "gamma": a.gamma, "exploration": f"ou theta={a.maddpg_ou_theta} sigma={a.maddpg_ou_sigma}",
                "replay_frames": a.maddpg_replay_size, "batch_frames": a.maddpg_batch_size, "policy_rate_hz": 20,
                "safety_layer": self.agent.actor.safety.config() if self.agent.actor.safety is not None else "none"}

    def init_from(self, ckpt: dict[str, Any], source: str = "checkpoint") -> None:
        """Fine-tuning: start from a checkpoint's actor (of any algorithm; its targets copied) and, from a MADDPG
        checkpoint, also its critics (fresh optimizers, an empty replay, this run's counters)."""
        if ckpt["dims"] != self._dims():
            raise ValueError(f"checkpoint dims {ckpt['dims']} do not fit this run's env")
        if ckpt.get("args", {}).get("algorithm") == "maddpg":
            self.agent.load_state_dict(ckpt["agent"])
        else:
            prefix = "actor."
            self.agent.actor.load_state_dict({k[len(prefix):]: v for k, v in ckpt["agent"].items()
                                              if k.startswith(prefix)})
            self.agent.target_actor.load_state_dict(self.agent.actor.state_dict())
        self.init_source = source

    def load_state_dict(self, ckpt: dict[str, Any]) -> None:
        """Resume: networks, optimizers, counters and random streams (the envs start fresh episodes, the replay
        refills)."""
        self.agent.load_state_dict(ckpt["agent"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.critic_optimizer.load_state_dict(ckpt["critic_optimizer"])
        self.iteration = ckpt["iteration"]
        self.global_step = ckpt["global_step"]
        self.init_source = ckpt.get("provenance", {}).get("init_from", "none")
        torch.set_rng_state(ckpt["torch_rng"])
        self.generator.set_state(ckpt["generator"])
