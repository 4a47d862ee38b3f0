"""CTDE PPO family on the batched fleet simulator: MARL-CC, MAPPO and IPPO in one file.

Reads top to bottom in the order it runs (after CleanRL's ppo_continuous_action.py):
`Args` -> `make_env` -> `Agent` (shared-parameter Gaussian actor on the local observation, with
its observation normalization inside, a centralized critic on the global state, and for MARL-CC a
centralized action-value critic) -> `Learner` (`iterate()` = one rollout of `num_steps` vector steps
and one clipped PPO update).

The algorithms differ only in each agent's advantage (T: the team reward, T_task: the team reward
without the learners' private costs, p_i: agent i's own jerk and fuel cost, n: learners in the env):

| algorithm  | value streams (critic heads)      | advantage of agent i                                           |
| ---------- | --------------------------------- | -------------------------------------------------------------- |
| marlcc     | T_task (shared), -p_i / N (own)    | w phi_i + (A_task - w sum_j phi_j) + A_private_i               |
| marlcc --no-shapley | the same                  | A_task + A_private_i                                           |
| marlcc --upstream-credit k | T_task of i and the k cars behind it (own), -p_i / N (own) | A_group_i + A_private_i |
| mappo      | T (shared)                        | A_team                                                         |
| ippo       | agent i's local reward             | A_local_i                                                      |

phi_i is agent i's Shapley value in the game v(S) = Q(s, a_S, mu_-S) - Q(s, mu) of the centralized
action-value critic: the team's expected return (the advantage over the policy's mean action) had
only the agents in S taken their sampled actions and everyone else their deterministic action (Shapley
Q-values, after SQDDPG / SHAQ). The coalitions are batched critic evaluations (exact for small N, Monte
Carlo with K permutations, or neighbourhood-factorised). The critic is fitted to the GAE team-task
advantages of earlier iterations before it scores this one (held out, so it cannot fit this rollout's
noise), and its credits count as far as they predict this rollout's sampled team advantages (their
least-squares weight, in [0, 1]); the rest of the sampled team advantage, which the critic does not
explain, goes to every learner in full, as MAPPO's team advantage does (an uninformative critic leaves
MAPPO's signal). The private costs depend on the agent's own action alone and are paid to it directly.
With `--upstream-credit k` the team's game is factorised by locality instead: a car's action reaches the cars
behind it first, so its marginal contribution to the team's return is (within the discount's horizon) its
contribution to the return of itself and the k cars behind it (an approximation: the truncation of networked
MARL's credit), and the sampled group advantage estimates it, the others' independent deviations averaging
out, without the critic's fit.

Both parts are in the units of the team's mean reward, so an agent weighs its own contribution to the
team's task (phi_i, or its part of the unexplained remainder) against its own cost (p_i / N) as the team
does. Splitting the remainder equally (/ n) would keep the credits summing to the team's advantage but
weigh each agent's own cost n times its task contribution: on the ring (n = 15 learners) the learners
were paid to save fuel by driving 3.1 m/s where CACC drives 5.4.

Episodes are episodic: a collision ends the return (no bootstrap), the time limit bootstraps from the
value of the true last observation (`info["final_obs"]`). `--no-belief` and `--no-dgc` are passed to
the simulator. Human-driven agents (`learning_mask` False) are left out of every loss and are dummy
players of the coalition game.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import nn

from marlcc.shared import features
from marlcc.shared.observation import LAYOUT
from marlcc.trainer import shapley
from marlcc.trainer.algos import imitation
from marlcc.trainer.env_api import StepResult, VecEnv, check_rollout_budget
from marlcc.trainer.sim import controllers
from marlcc.trainer.sim.controllers import ControllerConfig

ALGORITHMS = ("marlcc", "mappo", "ippo", "maddpg")


@dataclass
class Args:
    scenario: str = "testbed"
    """simulator scenario to train on (testbed, ring, intersection, merge)"""
    algorithm: str = "marlcc"
    """marlcc (Shapley credit), mappo (shared team reward), ippo (local rewards): this file's PPO; or maddpg
    (off-policy, a shared centralized Q-critic of each agent's local reward; trainer/algos/maddpg.py)"""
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
    gamma: float = 0.995
    """discount factor; 0.995 at 20 Hz looks ~10 s ahead (0.99 sees ~5 s, too short for the ring's recovery
    after the leader's dip)"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    continuing: bool = False
    """True: bootstrap through episode ends into the reset state (one continuing task). The default is episodic:
    a collision ends the return, only the time limit bootstraps (a crash then costs all the reward it forgoes)"""
    stagger_starts: bool = False
    """cut each env's first episode at a different point of the horizon ((e + 1) / E, shuffled; truncated and
    bootstrapped like the horizon; first episodes are left out of the episode statistics), so the envs run out of
    phase. Without it every env is at the same time of its episode in every rollout (64 steps of the ring's
    1,200) and each update fits one phase of the episode. Off by default: on the ring it halved the frames to a
    validation return of 300 (2 seeds) but not the final return, and on the testbed (1 seed) it ended 5 % lower
    (README, "Why ring runs peak and decline"); the shipped ring model trained with it"""
    num_minibatches: int = 16
    """minibatches per epoch (over all learning agents' samples)"""
    update_epochs: int = 10
    """PPO epochs per iteration (with 16 minibatches: 160 gradient steps per rollout, as CleanRL's continuous PPO
    takes per 2048 samples; 4 x 4 left the policy moving at an approximate KL of ~0.004 per iteration)"""
    clip_coef: float = 0.2
    """PPO ratio clip"""
    clip_value: bool = True
    """clip the (normalized) value update to clip_coef around the old value (the value normalizer rescales the
    critic's output layer when its statistics move, so old values and the critic stay in one scale)"""
    ent_coef: float = 0.0
    """entropy bonus coefficient"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """gradient clipping norm"""
    target_kl: float | None = 0.02
    """stop the update of an iteration early once a minibatch's approximate KL exceeds this (None: never); at 0.05
    the testbed's validation return swung by +-100 between evaluations"""
    init_log_std: float = -2.3
    """initial log standard deviation of the Gaussian policy in [-1, 1] action units (-2.3: 0.1 of the range, held
    for noise_hold_steps). Feedback linearization makes the car's acceleration the action itself and the reward
    charges jerk, so wide noise makes standing still the best policy (log-std -0.5); 0.3 held for 10 steps costs
    no more jerk, but against the one-sided safety layer it trains a mean that is too aggressive"""
    init_log_std_lateral: float | None = -2.3
    """initial log standard deviation of the lateral action alone (None: init_log_std); the lane-keeping assist
    holds the lane, so lateral exploration mostly touches walls"""
    log_std_bounds: tuple[float, float] = (-5.0, 0.0)
    """the policy's log standard deviation is clamped to this range"""
    final_log_std: float | None = None
    """anneal the exploration (PPO learners): the upper log-std bound goes linearly from the initial log-std
    (the larger of init_log_std and init_log_std_lateral, also with --no-learn-lateral: a -3.0 longitudinal
    log-std under the lateral's -2.3 is first capped at 41 % of the budget for a final -4.0) at the first
    iteration to this value at the end of the budget (None: no schedule, log_std_bounds only). The exported
    policy is the mean, and the mean adapts to the noise it trained under: on the ring a checkpoint trained at
    std 0.094 scored 319 deterministic, 225 with that noise, 307 with std 0.03. Annealed to -4.0 it did not stop
    the ring's decline (seeds 3 and 4; README, "Why ring runs peak and decline")"""
    learn_lateral: bool = True
    """the policy learns the lateral channel (a residual on the lane-keeping assist); --no-learn-lateral fixes it
    at 0 (mean, noise, log-probability and entropy), so the assist alone keeps the lane and the policy learns the
    longitudinal control only. On the testbed the learned lateral residual bought nothing (seed-3 policy, seed
    1000: return 187.0 learned, 187.3 with it zeroed; lane deviation 1.4 vs 0.2 cm) and did not transfer to the
    emulated fleet (estimator inconsistencies, a wall contact)"""
    noise_hold_steps: int = 10
    """exploration noise held for this many steps (1: redrawn every step); the action is the actor's mean at each
    step plus a noise drawn every k steps (as gSDE's sample frequency), so the car's jerk pays for exploration
    once per k steps and an exploratory brake or push lasts long enough to change what happens"""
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
    safety_layer: bool = True
    """cap the along-track action by the headway barrier (`SafetyLayer`, in training and in the exported model);
    only on envs that build observations with the shared layout"""
    safety_headway_s: float = 0.6
    """time headway T of the safety layer's barrier (0.6: CACC's spacing headway). At 0.3 (J_safe's minimum
    headway) the testbed learner drove faster than CACC but followed close and paid the spacing and J_safe terms
    (-39 and -28 a run); at 0.6 the same seed's validation peak went from 143-169 to 185, seeds 3 and 4
    reached 184 and 196 (CACC 167; README, issue 9)"""
    safety_rate_per_s: float = 2.0
    """how fast the barrier may be approached (its class-K gain, 1/s)"""
    safety_margin_factor: float = 1.0
    """the headway barrier's standstill margin, times the scenario's standstill gap (1.0: CACC's, 0.3 m on the
    testbed). At 0.5 the testbed learner queued 0.15 m behind the car ahead, 3 cm above the car's own range brake
    (`safety.min_gap_m` 0.12 on a noisy beam), which then braked the emulated fleet to a crawl"""
    safety_max_speed_factor: float = 1.1
    """the safety layer also caps the speed at this times the scenario's target speed (a barrier on v_max - v;
    0: no cap). Without it the testbed learner reached 1.2-1.55 m/s on the straights (target 0.9; CACC never
    exceeds it) and on the emulated fleet a car at 1.08 m/s left the lane into the wall after estimator
    inconsistencies (README, issue 9)"""
    safety_lane_margin_m: float = 0.03
    """the lateral barrier keeps the car's side this far inside the wall"""
    action_smoothing: float = 0.8
    """the safety layer first low-passes the along-track action: this share of the last applied one is kept
    (0.8 at 20 Hz: a 0.22 s time constant; the barrier after it still brakes at once). The policy's mean reacts
    to belief noise, and the reward charges the jerk"""
    shapley_method: str = "auto"
    """auto, exact, mc or factorised (marlcc only). With the additive action critic, mc and factorised are
    replaced by the additive game's closed form (each agent's own term: their exact value, one critic evaluation
    per sample; on the 22-car ring K=16 Monte Carlo took 16-31 s of a 27-58 s iteration)"""
    shapley_samples: int = 16
    """K, Monte Carlo permutations per sample (marlcc, method mc)"""
    shapley_neighbourhood: int = 4
    """M, the neighbourhood size (the agent included) of the factorised method"""
    q_hidden: tuple[int, ...] = (256, 256)
    """hidden layers of the centralized action-value critic (marlcc)"""
    q_form: str = "additive"
    """additive (the compatible advantage sum_i g_i(s) . (a_i - mu_i)) or mlp (any interaction); `ActionCritic`"""
    q_learning_rate: float = 1e-3
    """Adam learning rate of the action-value critic"""
    q_epochs: int = 4
    """passes of the action-value critic's regression over each rollout"""
    credit_residual: float = 1.0
    """weight of the part of the sampled team advantage the action-value critic does not explain, which every
    learner gets in full (1: as MAPPO's team advantage; 0: pure Shapley Q-value credit, as SQDDPG)"""
    own_terms: tuple[str, ...] = ("jerk", "fuel")
    """reward terms MARL-CC pays each car directly (its own value stream) instead of through the team's task
    stream: terms that are functions of the car's own motion (of trainer.sim.rewards: track, progress, jerk,
    fuel); the rest (spacing, headway, crossing, collision) are the interaction the coalition game shares"""
    upstream_credit: int = 0
    """marlcc: 0 plays the team's coalition game through the action-value critic; k > 0 uses locality instead: a
    car's driving reaches itself and the cars behind it first, so its Shapley value in the team game is about its
    value in the game of itself and the k cars behind it, and its task advantage is that group's sampled task
    return (in team units: the group's sum / N, humans included; no action critic). On the 22-car ring the critic
    explained none of the team advantage (credit weight 0-0.18) and each car's signal was 1/22 of it; with k = 4,
    seed 3 reached 1.11x CACC held-out (README)"""
    no_shapley: bool = False
    """ablation: marlcc without Shapley credit: each learner gets the team-task advantage in full, plus its own costs"""
    no_belief: bool = False
    """ablation: the simulator gives raw latest measurements instead of filtered beliefs"""
    no_dgc: bool = False
    """ablation: raw (accel, curvature) actions instead of the feedback-linearized virtual control"""
    maddpg_replay_size: int = 500_000
    """maddpg: replay capacity in environment frames, preallocated, observations stored as float16 (`maddpg.Replay`:
    at 5e5, 0.68 GB on the testbed's 5 cars, 1.35 GB with 10, 2.96 GB on the 22-car ring; float32 would take 1.14,
    2.27 and 4.99 GB). Not saved in checkpoints: --resume refills it and maddpg_learning_starts applies again"""
    maddpg_batch_size: int = 256
    """maddpg: replay frames per gradient step (each learning agent of a frame is one critic and one actor sample)"""
    maddpg_updates: int = 16
    """maddpg: gradient steps (critic, actor, targets) per iteration: at 64 x 64 frames one per 256 frames, so each
    frame is sampled about once (batch x updates / frames = 1); on the testbed (one thread) they take 0.7-0.9 s of
    a 2.5-3.1 s iteration"""
    maddpg_learning_starts: int = 10_000
    """maddpg: frames in the replay (collected with the initial actor and OU noise) before the first gradient step"""
    maddpg_tau: float = 0.01
    """maddpg: soft update rate of the target actor and critic (target += tau (online - target), MADDPG's 0.01)"""
    maddpg_actor_lr: float = 1e-4
    """maddpg: Adam learning rate of the actor (decayed to zero over the budget with anneal_lr)"""
    maddpg_critic_lr: float = 1e-3
    """maddpg: Adam learning rate of the critic (decayed to zero over the budget with anneal_lr)"""
    maddpg_hidden: tuple[int, ...] = (256, 256, 128)
    """maddpg: hidden layers of the shared centralized critic Q_i(s, o_i, i, a) (the paper's 256-256-128)"""
    maddpg_ou_theta: float = 0.15
    """maddpg: mean reversion per step (dt = 1) of the Ornstein-Uhlenbeck exploration noise, per env, agent, action"""
    maddpg_ou_sigma: float = 0.2
    """maddpg: OU noise scale in [-1, 1] action units (stationary std sigma / sqrt(2 theta - theta^2): 0.38)"""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """extra keyword arguments of the scenario (e.g. packet_loss)"""
    reward_weights: dict[str, float] = field(default_factory=dict)
    """reward weight overrides of the simulator (trainer.sim.rewards.RewardWeights, e.g. collision=50)"""
    comm: dict[str, float] = field(default_factory=dict)
    """radio overrides of the simulator (trainer.sim.comms.CommConfig, e.g. delay_mean_s=0.1 loss=0.2)"""
    torch_threads: int = 0
    """torch intra-op threads (0: torch's default)"""
    device: str = "cpu"
    """torch device"""
    compile_sim: bool = False
    """torch.compile the simulator's ray casts (truth, association, sigma points): steps about 1.5x faster after
    about 30 s of compiling, equal to eager within float rounding (falls back to eager if compiling fails)"""

    def __post_init__(self) -> None:
        self.log_std_bounds = tuple(float(x) for x in self.log_std_bounds)
        self.q_hidden = tuple(int(x) for x in self.q_hidden)
        self.maddpg_hidden = tuple(int(x) for x in self.maddpg_hidden)
        if len(self.log_std_bounds) != 2 or self.log_std_bounds[0] >= self.log_std_bounds[1]:
            raise ValueError(f"log_std_bounds must be (low, high) with low < high, got {self.log_std_bounds}")
        if self.final_log_std is not None and not self.log_std_bounds[0] <= self.final_log_std:
            raise ValueError(f"final_log_std {self.final_log_std} is below the lower log-std bound "
                             f"{self.log_std_bounds[0]}")
        if self.q_form not in ActionCritic.FORMS:
            raise ValueError(f"q_form {self.q_form!r}: choose one of {ActionCritic.FORMS}")
        if self.shapley_neighbourhood < 1:
            raise ValueError(f"shapley_neighbourhood must be >= 1, got {self.shapley_neighbourhood}")
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm {self.algorithm!r}: choose one of {ALGORITHMS}")
        if self.no_shapley and self.algorithm != "marlcc":
            raise ValueError(f"--no-shapley is an ablation of marlcc, not of {self.algorithm}")
        if self.upstream_credit < 0:
            raise ValueError(f"upstream_credit must be >= 0, got {self.upstream_credit}")
        if self.upstream_credit and (self.algorithm != "marlcc" or self.no_shapley):
            raise ValueError("upstream_credit is a credit of marlcc (without --no-shapley)")
        shapley.resolve_method(self.shapley_method, 1)
        if self.pretrain_controller not in (None, "cacc", "idm"):
            raise ValueError(f"pretrain_controller {self.pretrain_controller!r}: choose cacc, idm or None")
        if self.bc_coef > 0 and self.pretrain_controller is None:
            raise ValueError("bc_coef > 0 regularizes towards the pretrain controller: set pretrain_controller")
        check_rollout_budget(self, ("num_envs", "num_steps", "num_minibatches", "update_epochs", "total_env_steps",
                                    "noise_hold_steps"))
        if self.algorithm == "maddpg":
            if self.pretrain_controller is not None:
                raise ValueError("pretrain_controller is PPO's imitation start; maddpg does not take it")
            if self.continuing:
                raise ValueError("maddpg is episodic (a collision ends the return, the time limit bootstraps): "
                                 "--continuing is PPO's")
            check_rollout_budget(self, ("maddpg_batch_size", "maddpg_updates"))
            if self.maddpg_replay_size < self.num_envs:
                raise ValueError(f"maddpg_replay_size={self.maddpg_replay_size} holds less than one vector step "
                                 f"(num_envs={self.num_envs})")
            if not 0 <= self.maddpg_learning_starts <= min(self.maddpg_replay_size, self.total_env_steps):
                raise ValueError(f"maddpg_learning_starts={self.maddpg_learning_starts} must be in [0, min(replay "
                                 f"size, budget)]: more frames than the replay holds or the run collects, it would "
                                 "never take a gradient step")
            if not 0.0 < self.maddpg_tau <= 1.0:
                raise ValueError(f"maddpg_tau must be in (0, 1], got {self.maddpg_tau}")
            if not 0.0 < self.maddpg_ou_theta < 2.0 or self.maddpg_ou_sigma < 0.0:
                raise ValueError(f"OU noise needs 0 < theta < 2 (else it does not settle) and sigma >= 0, got theta "
                                 f"{self.maddpg_ou_theta}, sigma {self.maddpg_ou_sigma}")

    @property
    def frames_per_iteration(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def num_iterations(self) -> int:
        """PPO iterations in the budget, after the imitation frames (if any)."""
        imitation_frames = self.pretrain_rounds * self.pretrain_steps * self.num_envs if self.pretrain_controller else 0
        return max(1, (self.total_env_steps - imitation_frames) // self.frames_per_iteration)

    @property
    def run_name(self) -> str:
        flags = (("noshap", self.no_shapley), ("nobelief", self.no_belief), ("nodgc", self.no_dgc))
        tags = [t for t, on in flags if on]
        return "_".join([self.scenario, self.algorithm, *tags, f"s{self.seed}"])


def make_safety_layer(args: Args, env: VecEnv) -> SafetyLayer | None:
    """The safety layer for `env` (margin: safety_margin_factor x the scenario's standstill gap), None when off or
    when the env's observations are not the shared layout's."""
    scenario = getattr(env, "scenario", None)
    if not args.safety_layer or scenario is None or env.obs_dim != LAYOUT.size or args.no_dgc:
        return None
    ctrl, car = env.ctrl, scenario.vehicle
    lane_limit = min(r.lane_width_m for r in scenario.routes) / 2 - car.width_m / 2 - args.safety_lane_margin_m
    assist = 1.0 if getattr(getattr(env, "config", None), "lane_keeping_assist", True) else 0.0
    cap = (args.safety_max_speed_factor * scenario.target_speed_mps if args.safety_max_speed_factor > 0
           else SafetyLayer.NO_SPEED_CAP)
    return SafetyLayer(args.safety_margin_factor * scenario.standstill_m, args.safety_headway_s, args.safety_rate_per_s,
                       float(env.action_scale[0]), ctrl.stop_margin_m, ctrl.clearance_s, float(env.action_scale[1]),
                       max(lane_limit, 0.0), car.ref_offset_m, assist, args.action_smoothing, cap)


def barrier_policy(args: Args, env: VecEnv):
    """The safety layer alone at full along-track demand: `obs -> actions` in physical units that push +1 and
    let the headway barrier, the speed cap and the crossing clearance of `make_safety_layer(args, env)` decide
    (the lateral channel 0: the lane-keeping assist steers). A learner behind the same layer that always pushed
    would drive this, so it is the baseline a learned policy has to beat, beside CACC; MADDPG on the testbed
    converged to it (results/README.md)."""
    safety = make_safety_layer(args, env)
    if safety is None:
        raise ValueError("the barrier baseline needs the safety layer (shared observation layout, DGC on)")
    scale = env.action_scale

    def act(obs: torch.Tensor) -> torch.Tensor:
        push = torch.zeros(*obs.shape[:-1], env.action_dim, dtype=obs.dtype, device=obs.device)
        push[..., 0] = 1.0
        with torch.no_grad():
            return safety(obs, push) * scale.to(obs.device)
    return act


def make_env(args: Args) -> VecEnv:
    """The simulator's batched env for `args` (belief and DGC switched by the ablation flags)."""
    from marlcc.trainer.sim.env import FleetEnv, SimConfig

    kwargs = dict(args.env_kwargs)
    if args.num_agents is not None:
        kwargs["num_agents"] = args.num_agents
    config = SimConfig(num_envs=args.num_envs, belief=not args.no_belief, dgc=not args.no_dgc, seed=args.seed,
                       device=args.device, reward_overrides=dict(args.reward_weights), compile=args.compile_sim,
                       comm_overrides=dict(args.comm))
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


class SafetyLayer(nn.Module):
    """A fixed (not learned) layer between the actor's output and the car, from the policy's own observation:

    * along the track, the action is capped by `shared.features.barrier_accel_limit`, a control barrier on the
      time headway to what is ahead: the car ahead or, where the first-come-first-served rule says the car must
      yield at the next crossing, its stop point (`controllers.leader_terms`, the rule the classical baseline
      uses). It never accelerates: it only lowers the network's along-track action;
    * across it, the lateral action plus the lane-keeping assist is kept inside the lane barriers
      (`shared.features.lateral_barrier_bounds`).

    It is part of the policy: the simulator applies it in training and the exported model contains it, so the
    car runs what was trained."""

    PARAMS = ("margin_m", "headway_s", "rate_per_s", "accel_scale_mps2", "stop_margin_m", "clearance_s",
              "lateral_scale_mps2", "lane_limit_m", "ref_offset_m", "assist", "smoothing", "max_speed_mps")
    NO_SPEED_CAP = 1.0e3
    """max_speed_mps of a layer without a speed cap (and of layers saved before it had one)."""

    def __init__(self, margin_m: float, headway_s: float, rate_per_s: float, accel_scale_mps2: float,
                 stop_margin_m: float, clearance_s: float, lateral_scale_mps2: float = 1.0, lane_limit_m: float = 0.0,
                 ref_offset_m: float = 0.0, assist: float = 1.0, smoothing: float = 0.0,
                 max_speed_mps: float = NO_SPEED_CAP) -> None:
        super().__init__()
        values = (margin_m, headway_s, rate_per_s, accel_scale_mps2, stop_margin_m, clearance_s, lateral_scale_mps2,
                  lane_limit_m, ref_offset_m, assist, smoothing, max_speed_mps)
        self.values = dict(zip(self.PARAMS, (float(x) for x in values), strict=True))
        self.register_buffer("params", torch.tensor([self.values[k] for k in self.PARAMS]))
        self.crossing = ControllerConfig(standstill_m=margin_m, stop_margin_m=stop_margin_m, clearance_s=clearance_s)

    def config(self) -> dict[str, float]:
        return dict(self.values)

    def limit(self, obs: torch.Tensor) -> torch.Tensor:
        """[...] the along-track action bound in [-1, 1] units for observations [..., O]."""
        v = self.values
        speed, gap, closing, present = controllers.leader_terms(obs, self.crossing)
        bound = features.barrier_accel_limit(gap, closing, speed, present.float(), v["margin_m"], v["headway_s"],
                                             v["rate_per_s"])
        if v["max_speed_mps"] < self.NO_SPEED_CAP:
            bound = torch.minimum(bound, features.speed_barrier_accel_limit(speed, v["max_speed_mps"],
                                                                            v["rate_per_s"]))
        return bound / v["accel_scale_mps2"]

    def lateral_limits(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """([...], [...]) the lateral action's bounds in [-1, 1] units (the assist's share taken out)."""
        v = self.values
        d, e_psi = controllers.decode(obs, "own_lateral_offset"), controllers.decode(obs, "own_heading_error")
        speed, yaw_rate = controllers.decode(obs, "own_speed"), controllers.decode(obs, "own_yaw_rate")
        d_dot = features.lateral_rate(e_psi, speed, yaw_rate, v["ref_offset_m"])
        lo, hi = features.lateral_barrier_bounds(d, d_dot, v["lane_limit_m"], v["headway_s"], v["rate_per_s"])
        assist = v["assist"] * features.lane_keeping_accel(d, d_dot)
        return (lo - assist) / v["lateral_scale_mps2"], (hi - assist) / v["lateral_scale_mps2"]

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        along = action[..., 0]
        beta = self.values["smoothing"]
        if beta > 0.0:  # first-order filter on the along-track action: beta of the last applied one is kept
            previous = controllers.decode(obs, "prev_accel_along") / self.values["accel_scale_mps2"]
            along = beta * previous + (1.0 - beta) * along
        along = torch.minimum(along, self.limit(obs)).clamp(-1.0, 1.0)
        if self.values["lane_limit_m"] <= 0.0:
            return torch.cat([along.unsqueeze(-1), action[..., 1:]], dim=-1)
        lo, hi = self.lateral_limits(obs)
        lateral = torch.minimum(torch.maximum(action[..., 1], lo), hi).clamp(-1.0, 1.0)
        return torch.stack([along, lateral], dim=-1)


class Actor(nn.Module):
    """Decentralized Gaussian actor: local observation -> action in [-1, 1] (times action_scale = physical),
    followed by the fixed safety layer where there is one."""

    def __init__(self, obs_dim: int, action_dim: int, init_log_std: float = -2.3,
                 log_std_bounds: tuple[float, float] = (-5.0, 0.0), safety: SafetyLayer | None = None,
                 learn_lateral: bool = True) -> None:
        super().__init__()
        self.obs_norm = RunningNorm(obs_dim)
        self.net = mlp(obs_dim, action_dim, out_std=0.01)
        self.log_std = nn.Parameter(torch.full((action_dim,), init_log_std))
        self.log_std_bounds = tuple(log_std_bounds)
        self.safety = safety
        learned = torch.ones(action_dim)
        if not learn_lateral and action_dim > 1:
            learned[1] = 0.0
        self.register_buffer("learned", learned, persistent=False)
        """1 for each action channel the policy learns, 0 for one held at 0 (--no-learn-lateral)."""

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        """The network's mean action (before the safety layer: what the Gaussian is centred on); 0 on a channel
        it does not learn."""
        return torch.tanh(self.net(self.obs_norm(obs))) * self.learned

    def log_prob(self, dist: torch.distributions.Normal, action: torch.Tensor) -> torch.Tensor:
        """Log-probability of an action summed over the learned channels."""
        return (dist.log_prob(action) * self.learned).sum(-1)

    def entropy(self, dist: torch.distributions.Normal) -> torch.Tensor:
        return (dist.entropy() * self.learned).sum(-1)

    def constrain(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """An action in [-1, 1] through the safety layer (unchanged without one)."""
        action = action.clamp(-1.0, 1.0)
        return action if self.safety is None else self.safety(obs, action)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action (what is exported and what the car runs): the mean through the safety layer."""
        return self.constrain(obs, self.mean(obs))

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mean = self.mean(obs)
        std = self.log_std.clamp(*self.log_std_bounds).exp()
        return torch.distributions.Normal(mean, std.expand_as(mean))


def log_std_bounds_at(args: Args, iteration: int) -> tuple[float, float]:
    """The log-std clamp of an iteration: args.log_std_bounds, its upper end lowered by the final_log_std
    schedule (linear from the initial log-std at iteration 0 to final_log_std at num_iterations)."""
    low, high = args.log_std_bounds
    if args.final_log_std is None:
        return low, high
    start = max(x for x in (args.init_log_std, args.init_log_std_lateral) if x is not None)
    frac = min(1.0, iteration / max(1, args.num_iterations))
    return low, max(low, min(high, start + (args.final_log_std - start) * frac))


class Critic(nn.Module):
    """Centralized critic (training only): global state + the agent's own observation -> its values, one per
    value stream (`heads`)."""

    def __init__(self, state_dim: int, obs_dim: int, heads: int = 1) -> None:
        super().__init__()
        self.state_norm = RunningNorm(state_dim)
        self.obs_norm = RunningNorm(obs_dim)
        self.net = mlp(state_dim + obs_dim, heads, out_std=1.0)

    def forward(self, state: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """state [..., S], obs [..., N, O] -> normalized values [..., N, heads]."""
        s = self.state_norm(state).unsqueeze(-2).expand(*obs.shape[:-1], -1)
        return self.net(torch.cat([s, self.obs_norm(obs)], -1))

    @property
    def head(self) -> nn.Linear:
        return self.net[-1]


class ActionCritic(nn.Module):
    """Centralized action-value critic of MARL-CC (training only): the team-task advantage of a joint action over
    the policy's mean actions, A(s, a) = Q(s, a) - Q(s, mu), in units of `scale`, as a function of the deviations
    delta = a - mu (agents that do not learn have delta = 0, so they are dummy players). Two forms:

    * `additive` (default): A = sum_i g_i(s) . delta_i, the compatible advantage of policy-gradient theory (linear
      in the score (a - mu) / sigma^2 of a Gaussian policy). It has no state-only term to overfit, and its
      coalition values are exact: an agent's Shapley value is its own term;
    * `mlp`: A = f(s, delta) - f(s, 0), any interaction between the agents' deviations.
    """

    FORMS = ("additive", "mlp")

    def __init__(self, state_dim: int, num_agents: int, action_dim: int, hidden: tuple[int, ...] = (256, 256),
                 form: str = "additive") -> None:
        super().__init__()
        if form not in self.FORMS:
            raise ValueError(f"action critic form {form!r}: choose one of {self.FORMS}")
        self.form, self.num_agents, self.action_dim = form, num_agents, action_dim
        self.state_norm = RunningNorm(state_dim)
        self.scale = RunningNorm(1, clip=math.inf)
        """running statistics of the advantage targets (only their spread is used)"""
        inputs = state_dim if form == "additive" else state_dim + num_agents * action_dim
        outputs = num_agents * action_dim if form == "additive" else 1
        self.net = mlp(inputs, outputs, out_std=0.01, hidden=tuple(hidden))

    def forward(self, state: torch.Tensor, joint: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """state [..., S], joint and mean actions [..., N, A] -> normalized advantage [...]."""
        delta = joint - mean
        s = self.state_norm(state)
        if self.form == "additive":
            gains = self.net(s).unflatten(-1, (self.num_agents, self.action_dim))
            return (gains * delta).sum((-2, -1))
        zero = self.net(torch.cat([s, torch.zeros_like(delta).flatten(-2)], -1))
        return (self.net(torch.cat([s, delta.flatten(-2)], -1)) - zero).squeeze(-1)

    def advantage(self, state: torch.Tensor, joint: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """The advantage in reward units."""
        return self(state, joint, mean) * torch.sqrt(self.scale.var + 1e-8).float()

    def own_terms(self, state: torch.Tensor, joint: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """[..., N] each agent's term g_i(s) . delta_i of the additive form, in reward units: its exact Shapley
        value (an additive game's marginal contributions are the members' own terms, in every coalition), from
        one critic evaluation per state instead of one per coalition."""
        if self.form != "additive":
            raise ValueError(f"own_terms needs the additive form, this critic is {self.form!r}")
        gains = self.net(self.state_norm(state)).unflatten(-1, (self.num_agents, self.action_dim))
        return (gains * (joint - mean)).sum(-1) * torch.sqrt(self.scale.var + 1e-8).float()


class Agent(nn.Module):
    """Shared-parameter actor, centralized critic with its value normalizer (MAPPO's ValueNorm, kept
    output-preserving as in PopArt), and MARL-CC's action-value critic (None for the other algorithms)."""

    def __init__(self, obs_dim: int, state_dim: int, action_dim: int, init_log_std: float = -2.3,
                 heads: int = 1, log_std_bounds: tuple[float, float] = (-5.0, 0.0),
                 action_critic: ActionCritic | None = None, safety: SafetyLayer | None = None,
                 learn_lateral: bool = True) -> None:
        super().__init__()
        self.actor = Actor(obs_dim, action_dim, init_log_std, log_std_bounds, safety, learn_lateral)
        self.critic = Critic(state_dim, obs_dim, heads)
        self.value_norm = RunningNorm(heads, clip=math.inf)
        self.action_critic = action_critic

    def value(self, state: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Denormalized values [..., N, heads]."""
        return self.value_norm.denormalize(self.critic(state, obs))

    @torch.no_grad()
    def update_value_norm(self, returns: torch.Tensor) -> None:
        """Move the value normalizer's statistics to include `returns` [B, heads] and rescale the critic's output
        layer so that its denormalized values are unchanged (PopArt's 'preserving outputs'): stored old values,
        re-normalized with the new statistics, then equal what the critic outputs, and value clipping around
        them clips only real updates."""
        norm, head = self.value_norm, self.critic.head
        old_std, old_mean = torch.sqrt(norm.var + 1e-8), norm.mean.clone()
        norm.update(returns)
        new_std, new_mean = torch.sqrt(norm.var + 1e-8), norm.mean
        head.weight.mul_((old_std / new_std).float().unsqueeze(-1))
        head.bias.copy_(((old_std * head.bias.double() + old_mean - new_mean) / new_std).float())


@dataclass
class Rollout:
    """One iteration's samples, [T, E, N, ...] unless stated."""

    obs: torch.Tensor
    state: torch.Tensor
    """[T, E, S]"""
    actions: torch.Tensor
    """[T, E, N, A] the sampled (unclipped) actions in [-1, 1] units"""
    means: torch.Tensor
    """[T, E, N, A] the actor's mean actions (the default actions of the coalition game)"""
    logprobs: torch.Tensor
    rewards: torch.Tensor
    """[T, E, N, H] one reward per value stream"""
    dones: torch.Tensor
    """[T, E] float: the episode ended at this step (no advantage is carried across it)"""
    bootstrap: torch.Tensor
    """[T, E, N, H] where done: the value the step bootstraps from (the true last observation's value on a time
    limit, 0 on a terminal event)"""
    values: torch.Tensor
    """[T, E, N, H] denormalized values at collection"""
    mask: torch.Tensor
    """[T, E, N] bool: learning agents at this step (a copy: the env updates its mask in place on resets)"""
    hoods: torch.Tensor | None = None
    """[T, E, N, M] neighbourhoods of the factorised credit, else None"""


def compute_gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, next_value: torch.Tensor,
                gamma: float, lam: float, bootstrap: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalized advantage estimation over [T, E, N, ...]; dones [T, E] (1 = the episode ended at t).

    At a done step the value after it is `bootstrap[t]` (None: 0, a terminal end); elsewhere values[t + 1]
    (next_value after the last step). No advantage is carried across a done step.
    """
    T = rewards.shape[0]
    extra = (1,) * (rewards.dim() - 2)
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(T)):
        done = dones[t].view(*dones.shape[1:], *extra)
        following = next_value if t == T - 1 else values[t + 1]
        after_end = torch.zeros_like(following) if bootstrap is None else bootstrap[t]
        following = torch.where(done > 0, after_end, following)
        delta = rewards[t] + gamma * following - values[t]
        last = delta + gamma * lam * (1.0 - done) * last
        advantages[t] = last
    return advantages, advantages + values


def joint_actions(actions: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[..., N, A] the actions the env applies (clamped to [-1, 1]), zero for agents that do not learn."""
    return torch.where(mask.unsqueeze(-1), actions.clamp(-1.0, 1.0), torch.zeros_like(actions))


def coalition_advantages(critic: ActionCritic, state: torch.Tensor, actions: torch.Tensor, means: torch.Tensor,
                         mask: torch.Tensor, coalitions: torch.Tensor, chunk: int = 512) -> torch.Tensor:
    """v(S) = A(s, a_S, mu_-S) - A(s, mu) for every coalition: [B, C] from state [B, S], actions and means
    [B, N, A], mask [B, N] and coalitions [B, C, N] bool, in batched critic evaluations of `chunk` samples."""
    out = []
    for lo in range(0, state.shape[0], chunk):
        sl = slice(lo, lo + chunk)
        a, mu = joint_actions(actions[sl], mask[sl]), joint_actions(means[sl], mask[sl])
        joint = torch.where(coalitions[sl].unsqueeze(-1), a.unsqueeze(1), mu.unsqueeze(1))  # [b, C, N, A]
        s = state[sl].unsqueeze(1).expand(-1, joint.shape[1], -1)
        out.append(critic.advantage(s, joint, mu.unsqueeze(1).expand_as(joint)))
    return torch.cat(out)


class Learner:
    """Owns the env, the agent and the optimizer; `iterate()` runs one rollout and one update."""

    def __init__(self, args: Args, env: VecEnv | None = None) -> None:
        if args.algorithm == "maddpg":
            raise ValueError("algorithm maddpg is trainer/algos/maddpg.py's Learner: build it with "
                             "trainer.algos.make_learner(args)")
        self.args = args
        if args.torch_threads:
            torch.set_num_threads(args.torch_threads)
        torch.manual_seed(args.seed)
        self.device = torch.device(args.device)
        self.env = env if env is not None else make_env(args)
        e = self.env
        if args.upstream_credit and not hasattr(e, "upstream"):
            raise ValueError(f"upstream_credit needs an env that knows who follows whom; {type(e).__name__} has no "
                             "upstream()")
        action_critic = (ActionCritic(e.state_dim, e.num_agents, e.action_dim, args.q_hidden, args.q_form)
                         if self.uses_action_critic else None)
        self.agent = Agent(e.obs_dim, e.state_dim, e.action_dim, args.init_log_std, self.num_heads,
                           args.log_std_bounds, action_critic, make_safety_layer(args, e),
                           args.learn_lateral).to(self.device)
        self._set_log_std()
        ppo_params = [p for n, p in self.agent.named_parameters() if not n.startswith("action_critic.")]
        self.optimizer = torch.optim.Adam(ppo_params, lr=args.learning_rate, eps=1e-5)
        self.q_optimizer = (torch.optim.Adam(action_critic.parameters(), lr=args.q_learning_rate, eps=1e-5)
                            if action_critic is not None else None)
        self.generator = torch.Generator(device=self.device).manual_seed(args.seed + 1)
        self.iteration = 0
        self.global_step = 0
        self.episode_returns: list[float] = []
        """team returns of the episodes finished during the last iteration"""
        self.episode_infos: dict[str, list[float]] = {}
        """the env's `final_*` summaries of those episodes"""
        self._running_return = torch.zeros(e.num_envs, device=self.device)
        self._noise = torch.zeros(e.num_envs, e.num_agents, e.action_dim, device=self.device)
        self._noise_age = torch.full((e.num_envs,), args.noise_hold_steps, dtype=torch.long, device=self.device)
        self._next = e.reset(seed=args.seed)
        self._first_episode = torch.zeros(e.num_envs, dtype=torch.bool, device=self.device)
        """[E] the env is in its staggered (cut) first episode, which the episode statistics leave out"""
        if args.stagger_starts and hasattr(e, "stagger") and e.num_envs > 1:
            order = torch.randperm(e.num_envs, generator=torch.Generator().manual_seed(args.seed + 2))
            e.stagger((order.float() + 1.0) / e.num_envs)
            self._first_episode[:] = True
        self._credit_seconds = 0.0
        self.pretrained = False
        self.init_source = "none"

    @torch.no_grad()
    def _set_log_std(self) -> None:
        """The initial exploration: init_log_std, the lateral channel (action 1) init_log_std_lateral if set."""
        log_std = self.agent.actor.log_std
        log_std.fill_(self.args.init_log_std)
        if self.args.init_log_std_lateral is not None and log_std.numel() > 1:
            log_std[1] = self.args.init_log_std_lateral

    @property
    def uses_shapley(self) -> bool:
        return self.args.algorithm == "marlcc" and not self.args.no_shapley

    @property
    def uses_action_critic(self) -> bool:
        """The team's coalition game is played through the action-value critic (not with `upstream_credit`)."""
        return self.uses_shapley and not self.args.upstream_credit

    @property
    def num_heads(self) -> int:
        """Value streams: MARL-CC learns the team task and the agent's private cost apart."""
        return 2 if self.args.algorithm == "marlcc" else 1

    # -- the learning signal ------------------------------------------------------------------------
    def reward_streams(self, result: StepResult, mask: torch.Tensor, group: torch.Tensor | None = None
                       ) -> torch.Tensor:
        """[E, N, H] the rewards of the value streams (see the table at the top); mask [E, N]: the learners of
        the step (before the env's resets); group [E, N, N] bool (`upstream_credit`): car i's task stream sums
        the task rewards of the cars of row i instead of the whole team's."""
        if self.args.algorithm == "ippo":
            return result.reward.unsqueeze(-1)
        if self.args.algorithm == "mappo":
            return result.team_reward.view(-1, 1, 1).expand(*result.reward.shape, 1)
        n_all = result.reward.shape[-1]
        private = self.own_cost(result)
        private = torch.where(mask, private, torch.zeros_like(private)) / n_all
        if group is None:
            task = (result.team_reward + private.sum(-1)).unsqueeze(-1).expand_as(private)
        else:  # each car's task reward r_j + p_j / N, summed over its group (the team's: over everyone)
            task = (group.to(private.dtype) @ (result.reward / n_all + private).unsqueeze(-1)).squeeze(-1)
        return torch.stack([task, -private], dim=-1)

    def own_cost(self, result: StepResult) -> torch.Tensor:
        """[E, N] minus the sum of each car's own reward terms (`Args.own_terms`; the env's `private_cost`, jerk
        and fuel, where it reports no terms)."""
        terms = result.info.get("reward_terms")
        if terms is not None:
            unknown = sorted(set(self.args.own_terms) - set(terms))
            if unknown:
                raise ValueError(f"own_terms {unknown} are not reward terms of this env; it has {sorted(terms)}")
            return -sum((terms[t] for t in self.args.own_terms), torch.zeros_like(result.reward))
        private = result.info.get("private_cost")
        return torch.zeros_like(result.reward) if private is None else private

    def shapley_credit(self, rollout: Rollout) -> torch.Tensor:
        """[T, E, N] phi_i of the action-value critic's coalition game (see the top), zero for non-learners."""
        t0 = time.perf_counter()
        a, critic = self.args, self.agent.action_critic
        T, E, N, A = rollout.actions.shape
        B = T * E
        method = shapley.resolve_method(a.shapley_method, N)
        if critic.form == "additive" and method != "exact":
            # closed form: the additive game's exact credit, which MC and the factorised method only approximate;
            # the exact method (auto for N <= 8) still plays the 2^N coalitions, the reference it is tested against
            with torch.no_grad():
                phi = critic.own_terms(rollout.state.reshape(B, -1),
                                       joint_actions(rollout.actions, rollout.mask).reshape(B, N, A),
                                       joint_actions(rollout.means, rollout.mask).reshape(B, N, A)).reshape(T, E, N)
            self._credit_seconds += time.perf_counter() - t0
            return torch.where(rollout.mask, phi, torch.zeros_like(phi))
        hoods = rollout.hoods.reshape(B, N, -1) if (method == "factorised" and rollout.hoods is not None) else None
        if method == "factorised" and hoods is None:
            hoods = shapley.index_neighbourhoods(B, N, a.shapley_neighbourhood, self.device)
        plan = shapley.make_plan(method, B, N, a.shapley_samples, hoods, self.generator, self.device)
        with torch.no_grad():
            values = coalition_advantages(critic, rollout.state.reshape(B, -1), rollout.actions.reshape(B, N, A),
                                          rollout.means.reshape(B, N, A), rollout.mask.reshape(B, N),
                                          plan.coalitions)
        phi = plan.credit(values).reshape(T, E, N)
        self._credit_seconds += time.perf_counter() - t0
        return torch.where(rollout.mask, phi, torch.zeros_like(phi))

    def fit_action_critic(self, rollout: Rollout, task_advantage: torch.Tensor) -> dict[str, float]:
        """Regress the action-value critic onto the team-task advantages [T, E] of this rollout."""
        a, critic = self.args, self.agent.action_critic
        T, E, N, A = rollout.actions.shape
        state = rollout.state.reshape(T * E, -1)
        joint = joint_actions(rollout.actions, rollout.mask).reshape(T * E, N, A)
        mean = joint_actions(rollout.means, rollout.mask).reshape(T * E, N, A)
        target = task_advantage.reshape(-1)
        keep = rollout.mask.reshape(T * E, N).any(-1)
        state, joint, mean, target = state[keep], joint[keep], mean[keep], target[keep]
        if target.numel() == 0:
            return {}
        critic.scale.update(target.unsqueeze(-1))
        critic.state_norm.update(state)
        target_n = target / torch.sqrt(critic.scale.var + 1e-8).float()
        losses = []
        mb = max(1, target.numel() // a.num_minibatches)
        for _ in range(a.q_epochs):
            for idx in torch.randperm(target.numel(), device=self.device).split(mb):
                loss = 0.5 * ((critic(state[idx], joint[idx], mean[idx]) - target_n[idx]) ** 2).mean()
                self.q_optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(critic.parameters(), a.max_grad_norm)
                self.q_optimizer.step()
                losses.append(loss.item())
        return {"q_loss": sum(losses) / len(losses)}

    def advantages(self, rollout: Rollout, adv: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """[T, E, N] each agent's advantage from the streams' GAE advantages [T, E, N, H] (the table at the top)."""
        if adv.shape[-1] == 1:
            return adv[..., 0], {}
        mask = rollout.mask
        if self.args.upstream_credit:  # each car's own group's task advantage: its credit under locality
            return adv[..., 0] + adv[..., 1], {}
        n = mask.sum(-1).clamp(min=1)
        task = (adv[..., 0] * mask).sum(-1) / n  # [T, E] the team-task advantage (mean of the learners' estimates)
        private = adv[..., 1]
        if not self.uses_shapley:
            return task.unsqueeze(-1) + private, {}
        phi = self.shapley_credit(rollout)
        has = mask.any(-1)
        explained = phi.sum(-1)
        var = task[has].var()
        ev = (1.0 - (task - explained)[has].var() / var).item() if var > 0 else float("nan")
        # the critic scored this rollout without having seen it: trust its credits as far as they predict the
        # sampled team advantages (the least-squares weight of the held-out prediction, within [0, 1])
        centred = explained[has] - explained[has].mean()
        spread = (centred * centred).mean()
        weight = ((centred * (task[has] - task[has].mean())).mean() / spread).clamp(0.0, 1.0) if spread > 0 \
            else torch.zeros((), device=task.device)
        phi = weight * phi
        residual = task - phi.sum(-1)
        out = phi + (self.args.credit_residual * residual).unsqueeze(-1) + private
        stats = {"credit_explained_variance": ev, "credit_weight": float(weight),
                 "credit_abs_mean": phi[mask].abs().mean().item()}
        stats.update(self.fit_action_critic(rollout, task))
        return out, stats

    # -- one iteration ------------------------------------------------------------------------------
    @torch.no_grad()
    def collect(self) -> tuple[Rollout, torch.Tensor]:
        a, e, T = self.args, self.env, self.args.num_steps
        E = e.num_envs
        keys = ("obs", "state", "actions", "means", "logprobs", "rewards", "dones", "bootstrap", "values", "mask")
        buf: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
        hoods: list[torch.Tensor] = []
        want_hoods = (self.uses_action_critic and shapley.resolve_method(a.shapley_method, e.num_agents) == "factorised"
                      and hasattr(e, "neighbourhoods"))
        self.episode_returns, self.episode_infos = [], {}
        scale = e.action_scale.to(self.device)
        for _ in range(T):
            obs, state = self._next.obs, self._next.state
            mask = e.learning_mask.to(self.device).bool().clone()  # a copy: the env resets its mask in place
            if want_hoods:
                hoods.append(e.neighbourhoods(a.shapley_neighbourhood))
            group = e.upstream(a.upstream_credit) if a.upstream_credit else None
            dist = self.agent.actor.dist(obs)
            action = dist.mean + dist.stddev * self._exploration_noise() * self.agent.actor.learned
            values = self.agent.value(state, obs)
            result = e.step(self.agent.actor.constrain(obs, action) * scale)
            done = result.done.bool()
            bootstrap = torch.zeros_like(values)
            truncated = result.info.get("truncated")
            if a.continuing:
                done = torch.zeros_like(done)
            elif truncated is not None and "final_obs" in result.info and bool(truncated.any()):
                final = self.agent.value(result.info["final_state"], result.info["final_obs"])
                bootstrap = torch.where(truncated.view(-1, 1, 1), final, bootstrap)
            rewards = self.reward_streams(result, mask, group).float()
            for k, v in (("obs", obs), ("state", state), ("actions", action), ("means", dist.mean),
                         ("logprobs", self.agent.actor.log_prob(dist, action)), ("rewards", rewards),
                         ("dones", done.float()), ("bootstrap", bootstrap), ("values", values), ("mask", mask)):
                buf[k].append(v)
            self._track_episodes(result)
            self._noise_age = torch.where(result.done.bool(), torch.full_like(self._noise_age, a.noise_hold_steps),
                                          self._noise_age)
            self._next = result
            self.global_step += E
        rollout = Rollout(**{k: torch.stack(v) for k, v in buf.items()},
                          hoods=torch.stack(hoods) if hoods else None)
        next_value = self.agent.value(self._next.state, self._next.obs)
        return rollout, next_value

    def _exploration_noise(self) -> torch.Tensor:
        """[E, N, A] standard normal noise, redrawn per env every `noise_hold_steps` steps and at episode starts."""
        fresh = self._noise_age >= self.args.noise_hold_steps
        draw = torch.randn(self._noise.shape, generator=self.generator, device=self.device)
        self._noise = torch.where(fresh.view(-1, 1, 1), draw, self._noise)
        self._noise_age = torch.where(fresh, torch.ones_like(self._noise_age), self._noise_age + 1)
        return self._noise

    def _track_episodes(self, result: StepResult) -> None:
        self._running_return += result.team_reward
        ended = result.done.bool()
        if ended.any():
            truncated = result.info.get("truncated")
            cut = self._first_episode & (truncated.bool() if truncated is not None else ended)
            self._first_episode &= ~ended
            done = ended & ~cut
            if done.any():
                self.episode_returns += self._running_return[done].tolist()
                for key, val in result.info.items():
                    if key.startswith("final_") and torch.is_tensor(val) and val.shape[:1] == done.shape \
                            and val.dim() == 1:
                        self.episode_infos.setdefault(key[len("final_"):], []).extend(val[done].float().tolist())
            self._running_return[ended] = 0.0

    def update(self, rollout: Rollout, next_value: torch.Tensor) -> dict[str, float]:
        a = self.args
        adv_h, returns = compute_gae(rollout.rewards, rollout.values, rollout.dones, next_value, a.gamma,
                                     a.gae_lambda, rollout.bootstrap)
        advantages, credit_stats = self.advantages(rollout, adv_h)
        sel = rollout.mask
        self.agent.update_value_norm(returns[sel])
        T, E, N = sel.shape
        state = rollout.state.unsqueeze(2).expand(T, E, N, -1)
        b_obs, b_state = rollout.obs[sel], state[sel]
        b_act, b_logp = rollout.actions[sel], rollout.logprobs[sel]
        b_adv, b_ret = advantages[sel], returns[sel]
        b_old_v = self.agent.value_norm(rollout.values[sel])
        b_target = self.agent.value_norm(b_ret)
        B = b_obs.shape[0]
        mb = max(1, B // a.num_minibatches)
        b_label = imitation.controller_labels(self.env, a.pretrain_controller, b_obs) if a.bc_coef > 0 else None
        stats: dict[str, list[float]] = {k: [] for k in ("policy_loss", "value_loss", "entropy", "approx_kl",
                                                           "clipfrac", "value_clipfrac", "bc_loss")}
        stop = False
        for _ in range(a.update_epochs):
            perm = torch.randperm(B, device=self.device)
            for start in range(0, B, mb):
                idx = perm[start:start + mb]
                dist = self.agent.actor.dist(b_obs[idx])
                logp = self.agent.actor.log_prob(dist, b_act[idx])
                log_ratio = logp - b_logp[idx]
                ratio = log_ratio.exp()
                adv = b_adv[idx]
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                pg_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - a.clip_coef, 1 + a.clip_coef)).mean()
                # the critic sees each sample as a one-agent slice: state [B, S], obs [B, 1, O]
                v = self.agent.critic(b_state[idx], b_obs[idx].unsqueeze(1)).squeeze(-2)
                v_loss = (v - b_target[idx]) ** 2
                if a.clip_value:
                    delta = v - b_old_v[idx]
                    v_clip = b_old_v[idx] + delta.clamp(-a.clip_coef, a.clip_coef)
                    clipped_loss = (v_clip - b_target[idx]) ** 2
                    stats["value_clipfrac"].append((clipped_loss > v_loss).float().mean().item())
                    v_loss = torch.max(v_loss, clipped_loss)
                v_loss = 0.5 * v_loss.mean()
                entropy = self.agent.actor.entropy(dist).mean()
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
                    kl = ((ratio - 1) - log_ratio).mean().item()
                    stats["policy_loss"].append(pg_loss.item())
                    stats["value_loss"].append(v_loss.item())
                    stats["entropy"].append(entropy.item())
                    stats["approx_kl"].append(kl)
                    stats["clipfrac"].append(((ratio - 1).abs() > a.clip_coef).float().mean().item())
                if a.target_kl is not None and kl > a.target_kl:
                    stop = True
                    break
            if stop:
                break
        # normalizer statistics move only between iterations, so rollout and update see the same inputs
        self.agent.actor.obs_norm.update(b_obs)
        self.agent.critic.obs_norm.update(b_obs)
        self.agent.critic.state_norm.update(rollout.state)
        out = {k: sum(v) / len(v) for k, v in stats.items() if v}
        if stats["value_clipfrac"]:  # the first minibatch: the critic has not moved yet, so nothing may clip
            out["value_clipfrac_first"] = stats["value_clipfrac"][0]
        out["minibatches"] = float(len(stats["policy_loss"]))
        out["early_stop"] = float(stop)
        out["policy_std"] = self.agent.actor.log_std.clamp(*self.agent.actor.log_std_bounds).exp().mean().item()
        var_y = b_ret.var(0)
        residual = (b_ret - rollout.values[sel]).var(0)
        ev = torch.where(var_y > 0, 1 - residual / var_y.clamp(min=1e-12), torch.full_like(var_y, float("nan")))
        out["explained_variance"] = ev[0].item()
        if ev.numel() > 1:
            out["explained_variance_private"] = ev[1].item()
        out.update(credit_stats)
        return out

    def iterate(self) -> dict[str, float]:
        """One rollout and one PPO update (after the imitation phase, if any); returns the statistics."""
        a = self.args
        imitated = imitation.pretrain(self) if a.pretrain_controller and not self.pretrained else {}
        if a.anneal_lr:
            frac = 1.0 - self.iteration / max(1, a.num_iterations)
            self.optimizer.param_groups[0]["lr"] = frac * a.learning_rate
        self.agent.actor.log_std_bounds = log_std_bounds_at(a, self.iteration)
        t0 = time.perf_counter()
        self._credit_seconds = 0.0
        rollout, next_value = self.collect()
        t1 = time.perf_counter()
        stats = self.update(rollout, next_value)
        t2 = time.perf_counter()
        self.iteration += 1
        stats.update(iteration_stats(self, t1 - t0, t2 - t1), credit_s=self._credit_seconds,
                     mean_step_reward=rollout.rewards[..., 0][rollout.mask].mean().item(), **imitated)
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
            "q_optimizer": self.q_optimizer.state_dict() if self.q_optimizer is not None else None,
            "iteration": self.iteration,
            "global_step": self.global_step,
            "pretrained": self.pretrained,
            "torch_rng": torch.get_rng_state(),
            "generator": self.generator.get_state(),
            "dims": {"obs": self.env.obs_dim, "state": self.env.state_dim, "action": self.env.action_dim},
            "action_scale": self.env.action_scale.tolist(),
            "provenance": self.provenance(),
        }

    def provenance(self) -> dict[str, Any]:
        """How this policy came about (exported into the model's metadata)."""
        a = self.args
        if a.algorithm != "marlcc":
            credit = {"mappo": "team reward", "ippo": "local reward"}[a.algorithm]
        elif a.no_shapley:
            credit = "team task + own costs"
        elif a.upstream_credit:
            credit = f"shapley upstream k={a.upstream_credit} (the sampled task return of the car and the cars behind)"
        else:
            method = shapley.resolve_method(a.shapley_method, self.env.num_agents)
            if a.q_form == "additive" and method != "exact":
                credit = "shapley-q closed form (additive critic)"
            else:
                credit = f"shapley-q {method}" + (f" K={a.shapley_samples}" if method == "mc" else "") + \
                    (f" M={a.shapley_neighbourhood}" if method == "factorised" else "")
        return {"algorithm": a.algorithm, "credit": credit, "seed": a.seed, "frames": self.global_step,
                "iterations": self.iteration, "scenario": a.scenario, "env_kwargs": dict(a.env_kwargs),
                "pretraining": a.pretrain_controller if self.pretrained and a.pretrain_controller else "none",
                "init_from": self.init_source, "gamma": a.gamma, "init_log_std": a.init_log_std,
                "final_log_std": a.final_log_std,
                "noise_hold_steps": a.noise_hold_steps, "stagger_starts": a.stagger_starts, "policy_rate_hz": 20,
                "safety_layer": self.agent.actor.safety.config() if self.agent.actor.safety is not None else "none"}

    def init_from(self, ckpt: dict[str, Any], source: str = "checkpoint") -> None:
        """Fine-tuning: start from a checkpoint's networks and normalizers (fresh optimizers, this run's
        counters and init_log_std); the imitation phase counts as done."""
        if ckpt["dims"] != {"obs": self.env.obs_dim, "state": self.env.state_dim, "action": self.env.action_dim}:
            raise ValueError(f"checkpoint dims {ckpt['dims']} do not fit this run's env")
        self.agent.load_state_dict(ckpt["agent"])
        self._set_log_std()
        self.pretrained = True
        self.init_source = source

    def load_state_dict(self, ckpt: dict[str, Any]) -> None:
        """Resume: networks, optimizers, counters and random streams (the envs start fresh episodes)."""
        self.agent.load_state_dict(ckpt["agent"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        if self.q_optimizer is not None and ckpt.get("q_optimizer") is not None:
            self.q_optimizer.load_state_dict(ckpt["q_optimizer"])
        self.iteration = ckpt["iteration"]
        self.global_step = ckpt["global_step"]
        self.pretrained = ckpt.get("pretrained", False)
        self.init_source = ckpt.get("provenance", {}).get("init_from", "none")
        torch.set_rng_state(ckpt["torch_rng"])
        self.generator.set_state(ckpt["generator"])


def iteration_stats(learner: Any, rollout_s: float, update_s: float) -> dict[str, float]:
    """What every learner reports after an iteration (PPO's and MADDPG's): counters, speed, the episodes that
    ended in it (their mean team return and `final_*` summaries) and the actor's learning rate."""
    returns = learner.episode_returns
    stats = {"iteration": learner.iteration, "global_step": learner.global_step,
             "frames_per_s": learner.args.frames_per_iteration / (rollout_s + update_s), "rollout_s": rollout_s,
             "update_s": update_s, "episodes": len(returns),
             "episode_return": sum(returns) / len(returns) if returns else float("nan"),
             "learning_rate": learner.optimizer.param_groups[0]["lr"]}
    stats.update({f"episode_{key}": sum(vals) / len(vals) for key, vals in learner.episode_infos.items()})
    return stats


def actor_from_checkpoint(ckpt: dict[str, Any]) -> Actor:
    """The trained actor of a checkpoint (for evaluation and export)."""
    dims = ckpt["dims"]
    args = ckpt.get("args", {})
    prefix = "actor."
    weights = {k[len(prefix):]: v for k, v in ckpt["agent"].items() if k.startswith(prefix)}
    safety = SafetyLayer(*weights["safety.params"].tolist()) if "safety.params" in weights else None
    if safety is not None:
        weights["safety.params"] = safety.params  # a layer saved before the speed cap: its default (none) added
    actor = Actor(dims["obs"], dims["action"], log_std_bounds=tuple(args.get("log_std_bounds", (-5.0, 0.0))),
                  safety=safety, learn_lateral=args.get("learn_lateral", True))
    actor.load_state_dict(weights)
    return actor.eval()
