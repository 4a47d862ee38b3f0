"""CTDE PPO family on the batched fleet simulator: MARL-CC, MAPPO and IPPO in one file.

Reads top to bottom in the order it runs (after CleanRL's ppo_continuous_action.py):
`Args` -> `make_env` -> `Agent` (shared-parameter Gaussian actor on the local observation, with
its observation normalization inside, + a centralized critic on the global state) -> `Learner`
(`iterate()` = one rollout of `num_steps` vector steps and one clipped PPO update).

The algorithms differ only in each agent's learning signal:

| algorithm | reward of agent i at a step                                                      |
| --------- | -------------------------------------------------------------------------------- |
| marlcc    | Shapley credit phi_i of the team reward + v(empty)/n (the credits then sum to it) |
| mappo     | the team reward, shared by every agent                                            |
| ippo      | the agent's local reward                                                          |

`--no-shapley` (marlcc only) splits the team reward equally instead of by Shapley credit;
`--no-belief` and `--no-dgc` are passed to the simulator (raw measurements instead of beliefs;
raw accel/curvature instead of the feedback-linearized virtual control). Human-driven agents
(`learning_mask` False) are left out of every loss.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import nn

from marlcc.trainer import shapley
from marlcc.trainer.env_api import StepResult, VecEnv

ALGORITHMS = ("marlcc", "mappo", "ippo")


@dataclass
class Args:
    scenario: str = "testbed"
    """simulator scenario to train on (testbed, ring, intersection, merge)"""
    algorithm: str = "marlcc"
    """marlcc (Shapley credit), mappo (shared team reward) or ippo (local rewards)"""
    seed: int = 1
    """seed of torch, the simulator and the Shapley permutations"""
    total_env_steps: int = 1_000_000
    """training budget in environment frames (one frame = one step of one env, all agents)"""
    num_envs: int = 64
    """parallel environments E"""
    num_steps: int = 64
    """vector steps per rollout (frames per iteration = num_envs * num_steps)"""
    num_agents: int | None = None
    """agents per env (None: the scenario's default)"""
    learning_rate: float = 3e-4
    """Adam learning rate of actor and critic"""
    anneal_lr: bool = True
    """decay the learning rate linearly to zero over the budget"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    continuing: bool = True
    """bootstrap through episode ends into the reset state (one continuing task): ending early pays nothing"""
    num_minibatches: int = 4
    """minibatches per epoch (over all learning agents' samples)"""
    update_epochs: int = 4
    """PPO epochs per iteration"""
    clip_coef: float = 0.2
    """PPO ratio clip"""
    clip_value: bool = True
    """clip the (normalized) value update to clip_coef around the old value"""
    ent_coef: float = 0.0
    """entropy bonus coefficient"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """gradient clipping norm"""
    target_kl: float | None = None
    """stop the epochs of an iteration early above this approximate KL (None: never)"""
    init_log_std: float = -0.5
    """initial log standard deviation of the Gaussian policy (in [-1, 1] action units)"""
    pretrain_controller: str | None = None
    """imitate this classical controller (cacc) before PPO, a safe starting policy (None: start from scratch)"""
    pretrain_steps: int = 400
    """vector steps per imitation round (they count in the budget)"""
    pretrain_rounds: int = 3
    """DAgger rounds of the imitation (round 0 drives with the controller, later rounds with the actor)"""
    pretrain_epochs: int = 10
    """passes of the imitation regression over the aggregated samples, per round"""
    bc_coef: float = 0.0
    """keep the actor's mean near the pretrain controller's action on the rollout observations during PPO
    (behaviour-cloning regularized PPO; 0: off; needs pretrain_controller)"""
    shapley_method: str = "auto"
    """auto, exact, mc or factorised (marlcc only)"""
    shapley_samples: int = 100
    """K, Monte Carlo permutations per env and step"""
    no_shapley: bool = False
    """ablation: marlcc with the team reward split equally instead of by Shapley credit"""
    no_belief: bool = False
    """ablation: the simulator gives raw latest measurements instead of filtered beliefs"""
    no_dgc: bool = False
    """ablation: raw (accel, curvature) actions instead of the feedback-linearized virtual control"""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """extra keyword arguments of the scenario (e.g. packet_loss)"""
    reward_weights: dict[str, float] = field(default_factory=dict)
    """reward weight overrides of the simulator (trainer.sim.rewards.RewardWeights, e.g. collision=50)"""
    torch_threads: int = 0
    """torch intra-op threads (0: torch's default)"""
    device: str = "cpu"
    """torch device"""

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm {self.algorithm!r}: choose one of {ALGORITHMS}")
        if self.no_shapley and self.algorithm != "marlcc":
            raise ValueError(f"--no-shapley is an ablation of marlcc, not of {self.algorithm}")
        shapley.resolve_method(self.shapley_method, 1)
        if self.pretrain_controller not in (None, "cacc", "idm"):
            raise ValueError(f"pretrain_controller {self.pretrain_controller!r}: choose cacc, idm or None")
        if self.bc_coef > 0 and self.pretrain_controller is None:
            raise ValueError("bc_coef > 0 regularizes towards the pretrain controller: set pretrain_controller")
        for name in ("num_envs", "num_steps", "num_minibatches", "update_epochs", "total_env_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.total_env_steps < self.frames_per_iteration:
            raise ValueError(f"total_env_steps={self.total_env_steps} is less than one iteration "
                             f"(num_envs * num_steps = {self.frames_per_iteration})")

    @property
    def frames_per_iteration(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def num_iterations(self) -> int:
        """PPO iterations in the budget, after the imitation frames (if any)."""
        imitation = self.pretrain_rounds * self.pretrain_steps * self.num_envs if self.pretrain_controller else 0
        return max(1, (self.total_env_steps - imitation) // self.frames_per_iteration)

    @property
    def run_name(self) -> str:
        flags = (("noshap", self.no_shapley), ("nobelief", self.no_belief), ("nodgc", self.no_dgc))
        tags = [t for t, on in flags if on]
        return "_".join([self.scenario, self.algorithm, *tags, f"s{self.seed}"])


def make_env(args: Args) -> VecEnv:
    """The simulator's batched env for `args` (belief and DGC switched by the ablation flags)."""
    from marlcc.trainer.sim.env import FleetEnv, SimConfig

    kwargs = dict(args.env_kwargs)
    if args.num_agents is not None:
        kwargs["num_agents"] = args.num_agents
    config = SimConfig(num_envs=args.num_envs, belief=not args.no_belief, dgc=not args.no_dgc, seed=args.seed,
                       device=args.device, reward_overrides=dict(args.reward_weights))
    return FleetEnv(args.scenario, config, **kwargs)


class RunningNorm(nn.Module):
    """Running mean and variance of features (parallel-merge update); buffers travel with the model."""

    def __init__(self, dim: int, clip: float = 10.0) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.tensor(1e-4))
        self.clip = clip

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, self.mean.shape[0]).double()
        n = x.shape[0]
        if n == 0:
            return
        mean, var = x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = mean - self.mean
        new_mean = self.mean + delta * n / total
        m2 = self.var * self.count + var * n + delta**2 * self.count * n / total
        self.mean.copy_(new_mean)
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / torch.sqrt(self.var + 1e-8)).clamp(-self.clip, self.clip)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.sqrt(self.var + 1e-8) + self.mean


def layer_init(layer: nn.Linear, std: float = math.sqrt(2), bias: float = 0.0) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


def mlp(inputs: int, outputs: int, out_std: float, hidden: tuple[int, ...] = (256, 256, 128)) -> nn.Sequential:
    """The paper's 256-256-128 ReLU network."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [layer_init(nn.Linear(inputs, width)), nn.ReLU()]
        inputs = width
    return nn.Sequential(*layers, layer_init(nn.Linear(inputs, outputs), std=out_std))


class Actor(nn.Module):
    """Decentralized Gaussian actor: local observation -> action in [-1, 1] (times action_scale = physical)."""

    def __init__(self, obs_dim: int, action_dim: int, init_log_std: float = -0.5) -> None:
        super().__init__()
        self.obs_norm = RunningNorm(obs_dim)
        self.net = mlp(obs_dim, action_dim, out_std=0.01)
        self.log_std = nn.Parameter(torch.full((action_dim,), init_log_std))

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(self.obs_norm(obs)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action (what is exported and what the car runs)."""
        return self.mean(obs)

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mean = self.mean(obs)
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))


class Critic(nn.Module):
    """Centralized critic (training only): global state + the agent's own observation -> its value."""

    def __init__(self, state_dim: int, obs_dim: int) -> None:
        super().__init__()
        self.state_norm = RunningNorm(state_dim)
        self.obs_norm = RunningNorm(obs_dim)
        self.net = mlp(state_dim + obs_dim, 1, out_std=1.0)

    def forward(self, state: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """state [..., S], obs [..., N, O] -> normalized values [..., N]."""
        s = self.state_norm(state).unsqueeze(-2).expand(*obs.shape[:-1], -1)
        return self.net(torch.cat([s, self.obs_norm(obs)], -1)).squeeze(-1)


class Agent(nn.Module):
    """Shared-parameter actor, centralized critic and the value normalizer (MAPPO's ValueNorm)."""

    def __init__(self, obs_dim: int, state_dim: int, action_dim: int, init_log_std: float = -0.5) -> None:
        super().__init__()
        self.actor = Actor(obs_dim, action_dim, init_log_std)
        self.critic = Critic(state_dim, obs_dim)
        self.value_norm = RunningNorm(1, clip=math.inf)

    def value(self, state: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Denormalized values [..., N]."""
        return self.value_norm.denormalize(self.critic(state, obs).unsqueeze(-1)).squeeze(-1)


@dataclass
class Rollout:
    """One iteration's samples, [T, E, N, ...] unless stated."""

    obs: torch.Tensor
    state: torch.Tensor
    """[T, E, S]"""
    actions: torch.Tensor
    """[T, E, N, A] the sampled (unclipped) actions in [-1, 1] units"""
    logprobs: torch.Tensor
    rewards: torch.Tensor
    dones: torch.Tensor
    """[T, E] float: the episode ended at this step"""
    values: torch.Tensor
    mask: torch.Tensor
    """[T, E, N] bool: learning agents"""


def compute_gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, next_value: torch.Tensor,
                gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalized advantage estimation over [T, E, N]; dones [T, E] (1 = the episode ended at t)."""
    T = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(T)):
        nonterminal = (1.0 - dones[t]).unsqueeze(-1)
        following = next_value if t == T - 1 else values[t + 1]
        delta = rewards[t] + gamma * following * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        advantages[t] = last
    return advantages, advantages + values


class Learner:
    """Owns the env, the agent and the optimizer; `iterate()` runs one rollout and one update."""

    def __init__(self, args: Args, env: VecEnv | None = None) -> None:
        self.args = args
        if args.torch_threads:
            torch.set_num_threads(args.torch_threads)
        torch.manual_seed(args.seed)
        self.device = torch.device(args.device)
        self.env = env if env is not None else make_env(args)
        e = self.env
        self.agent = Agent(e.obs_dim, e.state_dim, e.action_dim, args.init_log_std).to(self.device)
        self.optimizer = torch.optim.Adam(self.agent.parameters(), lr=args.learning_rate, eps=1e-5)
        self.generator = torch.Generator(device=self.device).manual_seed(args.seed + 1)
        self.iteration = 0
        self.global_step = 0
        self.episode_returns: list[float] = []
        """team returns of the episodes finished during the last iteration"""
        self.episode_infos: dict[str, list[float]] = {}
        """the env's `final_*` summaries of those episodes"""
        self._running_return = torch.zeros(e.num_envs, device=self.device)
        self._next = e.reset(seed=args.seed)
        self._credit_seconds = 0.0
        self.pretrained = False

    # -- the learning signal ------------------------------------------------------------------------
    def agent_rewards(self, result: StepResult, mask: torch.Tensor, credit: torch.Tensor | None) -> torch.Tensor:
        """[E, N] the reward each agent learns from (see the table at the top)."""
        if self.args.algorithm == "ippo":
            return result.reward
        if self.args.algorithm == "mappo":
            return result.team_reward.unsqueeze(1).expand_as(result.reward)
        if credit is None:  # marlcc --no-shapley
            n_learn = mask.sum(1, keepdim=True).clamp(min=1)
            return (result.team_reward.unsqueeze(1) / n_learn).expand_as(result.reward)
        return credit

    def shapley_credit(self, env_actions: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """[E, N] phi_i + v(empty)/n over learning agents, from one batched counterfactual call."""
        t0 = time.perf_counter()
        e = self.env
        hoods_fn = getattr(e, "neighbourhoods", None)
        method = shapley.resolve_method(self.args.shapley_method, e.num_agents)
        hoods = hoods_fn(shapley.DEFAULT_NEIGHBOURHOOD) if (method == "factorised" and hoods_fn) else None
        plan = shapley.make_plan(method, e.num_envs, e.num_agents, self.args.shapley_samples, hoods,
                                 self.generator, self.device)
        values = e.coalition_values(env_actions, plan.coalitions)
        phi = plan.credit(values)
        n_learn = mask.sum(1, keepdim=True).clamp(min=1)
        credit = torch.where(mask, phi + values[:, :1] / n_learn, torch.zeros_like(phi))
        self._credit_seconds += time.perf_counter() - t0
        return credit

    # -- one iteration ------------------------------------------------------------------------------
    @torch.no_grad()
    def collect(self) -> tuple[Rollout, torch.Tensor]:
        a, e, T = self.args, self.env, self.args.num_steps
        E = e.num_envs
        buf = {k: [] for k in ("obs", "state", "actions", "logprobs", "rewards", "dones", "values", "mask")}
        self.episode_returns, self.episode_infos = [], {}
        scale = e.action_scale.to(self.device)
        for _ in range(T):
            obs, state = self._next.obs, self._next.state
            mask = e.learning_mask.to(self.device).bool()
            dist = self.agent.actor.dist(obs)
            action = dist.sample()
            env_actions = action.clamp(-1.0, 1.0) * scale
            credit = self.shapley_credit(env_actions, mask) if a.algorithm == "marlcc" and not a.no_shapley else None
            result = e.step(env_actions)
            reward = self.agent_rewards(result, mask, credit)
            buf["obs"].append(obs)
            buf["state"].append(state)
            buf["actions"].append(action)
            buf["logprobs"].append(dist.log_prob(action).sum(-1))
            buf["rewards"].append(reward.float())
            # continuing: an episode end is a reset inside one task, so a collision costs its penalty plus
            # the restart instead of ending a stream of negative rewards (which would make crashing pay)
            buf["dones"].append(torch.zeros_like(result.done, dtype=torch.float) if a.continuing
                                else result.done.float())
            buf["values"].append(self.agent.value(state, obs))
            buf["mask"].append(mask)
            self._track_episodes(result)
            self._next = result
            self.global_step += E
        rollout = Rollout(**{k: torch.stack(v) for k, v in buf.items()})
        next_value = self.agent.value(self._next.state, self._next.obs)
        return rollout, next_value

    def _track_episodes(self, result: StepResult) -> None:
        self._running_return += result.team_reward
        done = result.done.bool()
        if done.any():
            self.episode_returns += self._running_return[done].tolist()
            for key, val in result.info.items():
                if key.startswith("final_") and torch.is_tensor(val) and val.shape[:1] == done.shape:
                    self.episode_infos.setdefault(key[len("final_"):], []).extend(val[done].float().tolist())
            self._running_return[done] = 0.0

    def update(self, rollout: Rollout, next_value: torch.Tensor) -> dict[str, float]:
        a = self.args
        advantages, returns = compute_gae(rollout.rewards, rollout.values, rollout.dones, next_value,
                                          a.gamma, a.gae_lambda)
        self.agent.value_norm.update(returns[rollout.mask].unsqueeze(-1))
        T, E, N = rollout.rewards.shape
        state = rollout.state.unsqueeze(2).expand(T, E, N, -1)
        sel = rollout.mask
        b_obs, b_state = rollout.obs[sel], state[sel]
        b_act, b_logp = rollout.actions[sel], rollout.logprobs[sel]
        b_adv, b_ret = advantages[sel], returns[sel]
        b_old_v = self.agent.value_norm(rollout.values[sel].unsqueeze(-1)).squeeze(-1)
        b_target = self.agent.value_norm(b_ret.unsqueeze(-1)).squeeze(-1)
        B = b_obs.shape[0]
        mb = max(1, B // a.num_minibatches)
        b_label = self._controller_labels(b_obs) if a.bc_coef > 0 else None
        stats: dict[str, list[float]] = {k: [] for k in ("policy_loss", "value_loss", "entropy", "approx_kl",
                                                           "clipfrac", "bc_loss")}
        for _ in range(a.update_epochs):
            perm = torch.randperm(B, device=self.device)
            for start in range(0, B, mb):
                idx = perm[start:start + mb]
                dist = self.agent.actor.dist(b_obs[idx])
                logp = dist.log_prob(b_act[idx]).sum(-1)
                log_ratio = logp - b_logp[idx]
                ratio = log_ratio.exp()
                adv = b_adv[idx]
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                pg_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - a.clip_coef, 1 + a.clip_coef)).mean()
                # the critic sees each sample as a one-agent slice: state [B, S], obs [B, 1, O]
                v = self.agent.critic(b_state[idx], b_obs[idx].unsqueeze(1)).squeeze(-1)
                v_loss = (v - b_target[idx]) ** 2
                if a.clip_value:
                    v_clip = b_old_v[idx] + (v - b_old_v[idx]).clamp(-a.clip_coef, a.clip_coef)
                    v_loss = torch.max(v_loss, (v_clip - b_target[idx]) ** 2)
                v_loss = 0.5 * v_loss.mean()
                entropy = dist.entropy().sum(-1).mean()
                loss = pg_loss + a.vf_coef * v_loss - a.ent_coef * entropy
                if b_label is not None:
                    bc_loss = ((self.agent.actor.mean(b_obs[idx]) - b_label[idx]) ** 2).sum(-1).mean()
                    loss = loss + a.bc_coef * bc_loss
                    stats["bc_loss"].append(bc_loss.item())
                self.optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.agent.parameters(), a.max_grad_norm)
                self.optimizer.step()
                with torch.no_grad():
                    stats["policy_loss"].append(pg_loss.item())
                    stats["value_loss"].append(v_loss.item())
                    stats["entropy"].append(entropy.item())
                    stats["approx_kl"].append(((ratio - 1) - log_ratio).mean().item())
                    stats["clipfrac"].append(((ratio - 1).abs() > a.clip_coef).float().mean().item())
            if a.target_kl is not None and stats["approx_kl"][-1] > a.target_kl:
                break
        # normalizer statistics move only between iterations, so rollout and update see the same inputs
        self.agent.actor.obs_norm.update(b_obs)
        self.agent.critic.obs_norm.update(b_obs)
        self.agent.critic.state_norm.update(rollout.state)
        out = {k: sum(v) / len(v) for k, v in stats.items() if v}
        var_y = b_ret.var()
        residual = (b_ret - rollout.values[sel]).var()
        out["explained_variance"] = float("nan") if var_y == 0 else (1 - residual / var_y).item()
        return out

    @torch.no_grad()
    def _controller_labels(self, obs: torch.Tensor) -> torch.Tensor:
        """The pretrain controller's actions in [-1, 1] for observations [..., O]."""
        from marlcc.trainer.evaluate import controller_policy

        scale = self.env.action_scale.to(self.device)
        return (controller_policy(self.env, self.args.pretrain_controller)(obs) / scale).clamp(-1.0, 1.0)

    @torch.no_grad()
    def _drive_and_label(self, drive_with_actor: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(obs [B, O], the controller's actions in [-1, 1] [B, A], states [T, E, S]) over `pretrain_steps`,
        driving with the controller or with the actor's mean (DAgger: the states the actor itself visits)."""
        a, e = self.args, self.env
        scale = e.action_scale.to(self.device)
        obs, targets, states = [], [], []
        for _ in range(a.pretrain_steps):
            mask = e.learning_mask.to(self.device).bool()
            label = self._controller_labels(self._next.obs)
            drive = self.agent.actor(self._next.obs).clamp(-1.0, 1.0) if drive_with_actor else label
            obs.append(self._next.obs[mask])
            targets.append(label[mask])
            states.append(self._next.state)
            self._next = e.step(torch.where(mask.unsqueeze(-1), drive, label) * scale)
            self._track_episodes(self._next)
            self.global_step += e.num_envs
        return torch.cat(obs), torch.cat(targets), torch.stack(states)

    def pretrain(self) -> dict[str, float]:
        """Imitation of `pretrain_controller` by DAgger: round 0 drives with the controller, later rounds with
        the actor; every visited observation is labelled with the controller's action and the actor's mean
        regresses onto the aggregate. Normalizer statistics come from the first round."""
        a = self.args
        opt = torch.optim.Adam(self.agent.actor.net.parameters(), lr=1e-3)
        data_obs, data_tgt = [], []
        for round_ in range(a.pretrain_rounds):
            obs, targets, states = self._drive_and_label(drive_with_actor=round_ > 0)
            if round_ == 0:
                self.agent.actor.obs_norm.update(obs)
                self.agent.critic.obs_norm.update(obs)
                self.agent.critic.state_norm.update(states)
            data_obs.append(obs)
            data_tgt.append(targets)
            all_obs, all_tgt = torch.cat(data_obs), torch.cat(data_tgt)
            for _ in range(a.pretrain_epochs):
                for idx in torch.randperm(all_obs.shape[0], device=self.device).split(4096):
                    loss = ((self.agent.actor.mean(all_obs[idx]) - all_tgt[idx]) ** 2).mean()
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
        with torch.no_grad():
            mse = ((self.agent.actor.mean(all_obs) - all_tgt) ** 2).mean().item()
        self.pretrained = True
        return {"imitation_mse": mse, "imitation_samples": float(all_obs.shape[0])}

    def iterate(self) -> dict[str, float]:
        """One rollout and one PPO update (after the imitation phase, if any); returns the statistics."""
        a = self.args
        imitation = self.pretrain() if a.pretrain_controller and not self.pretrained else {}
        if a.anneal_lr:
            frac = 1.0 - self.iteration / max(1, a.num_iterations)
            self.optimizer.param_groups[0]["lr"] = frac * a.learning_rate
        t0 = time.perf_counter()
        self._credit_seconds = 0.0
        rollout, next_value = self.collect()
        t1 = time.perf_counter()
        stats = self.update(rollout, next_value)
        t2 = time.perf_counter()
        self.iteration += 1
        stats.update(
            iteration=self.iteration,
            global_step=self.global_step,
            frames_per_s=a.frames_per_iteration / (t2 - t0),
            rollout_s=t1 - t0,
            update_s=t2 - t1,
            credit_s=self._credit_seconds,
            mean_step_reward=rollout.rewards[rollout.mask].mean().item(),
            episodes=len(self.episode_returns),
            episode_return=(sum(self.episode_returns) / len(self.episode_returns)) if self.episode_returns
            else float("nan"),
            learning_rate=self.optimizer.param_groups[0]["lr"],
            **imitation,
        )
        for key, vals in self.episode_infos.items():
            stats[f"episode_{key}"] = sum(vals) / len(vals)
        return stats

    @property
    def done(self) -> bool:
        return self.iteration >= self.args.num_iterations

    # -- checkpoints --------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "args": asdict(self.args),
            "agent": self.agent.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "iteration": self.iteration,
            "global_step": self.global_step,
            "pretrained": self.pretrained,
            "torch_rng": torch.get_rng_state(),
            "generator": self.generator.get_state(),
            "dims": {"obs": self.env.obs_dim, "state": self.env.state_dim, "action": self.env.action_dim},
            "action_scale": self.env.action_scale.tolist(),
        }

    def init_from(self, ckpt: dict[str, Any]) -> None:
        """Fine-tuning: start from a checkpoint's networks and normalizers (a fresh optimizer, this run's
        counters and init_log_std); the imitation phase counts as done."""
        if ckpt["dims"] != {"obs": self.env.obs_dim, "state": self.env.state_dim, "action": self.env.action_dim}:
            raise ValueError(f"checkpoint dims {ckpt['dims']} do not fit this run's env")
        self.agent.load_state_dict(ckpt["agent"])
        with torch.no_grad():
            self.agent.actor.log_std.fill_(self.args.init_log_std)
        self.pretrained = True

    def load_state_dict(self, ckpt: dict[str, Any]) -> None:
        """Resume: networks, optimizer, counters and random streams (the envs start fresh episodes)."""
        self.agent.load_state_dict(ckpt["agent"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.iteration = ckpt["iteration"]
        self.global_step = ckpt["global_step"]
        self.pretrained = ckpt.get("pretrained", False)
        torch.set_rng_state(ckpt["torch_rng"])
        self.generator.set_state(ckpt["generator"])


def actor_from_checkpoint(ckpt: dict[str, Any]) -> Actor:
    """The trained actor of a checkpoint (for evaluation and export)."""
    dims = ckpt["dims"]
    agent = Agent(dims["obs"], dims["state"], dims["action"])
    agent.load_state_dict(ckpt["agent"])
    return agent.actor.eval()
