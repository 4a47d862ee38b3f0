"""`FleetEnv`: the vectorized fleet simulator behind the `trainer.env_api.VecEnv` protocol.

One step (20 Hz on the testbed), for every env and agent at once:
1. actions -> virtual controls (learners; plus the lane-keeping assist), IDM for humans, the speed
   profile for scripted cars -> actuator commands through the shared feedback linearization, computed
   on each car's own belief (humans and scripted cars on the truth);
2. the true state advances with the shared model (`core.advance`); rewards from the states before
   and after (`rewards.step_rewards`); the team reward is their mean;
3. sensing (IMU every step, ultrasonic at 10 Hz), message reception, the batched UKF
   (predict, IMU, ranges, gap to the car ahead), the own belief broadcast;
4. observations (`observe.build`) and the critic's global state; envs that ended are reset.

`coalition_values` steps the same state under per-coalition joint actions without changing it:
each agent's next state is computed once under its own action and once under the default action,
and each coalition selects per agent, so the cost is two dynamics steps plus C reward evaluations.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from marlcc.shared import controllers as shared_controllers
from marlcc.shared import estimation, features
from marlcc.shared.estimation import AMBIGUOUS_RANGE_STD_M, NOISE
from marlcc.shared.model import Randomization, randomize
from marlcc.shared.observation import LAYOUT
from marlcc.shared.sensors import ULTRASONIC_MAX_M
from marlcc.trainer.env_api import Observation, StepResult
from marlcc.trainer.scenarios import registry
from marlcc.trainer.scenarios.base import Scenario
from marlcc.trainer.sim import belief_filter as bf
from marlcc.trainer.sim import comms, observe
from marlcc.trainer.sim.controllers import fcfs_terms
from marlcc.trainer.sim.core import (
    BIG_M,
    Context,
    RouteMap,
    advance,
    build_context,
    command,
    conflict_table,
    gather_agents,
    leaders,
    nearest,
    torch_params,
)
from marlcc.trainer.sim.rewards import RewardConsts, RewardWeights, step_rewards
from marlcc.trainer.sim.sensing import (
    SensorConfig,
    WallIndex,
    imu_reading,
    mounts_for,
    noisy_ranges,
    scenario_walls,
    true_ranges,
)
from marlcc.trainer.sim.stages import StageTimes, untimed

STATE_FEATURES = 9
"""Per-agent entries of the critic's global state (see `FleetEnv.global_state`)."""
INITIAL_STD = (0.05, 0.02, 0.02, 0.05, 0.02)
"""1-sigma of the initial belief around the start pose (the cars start from a known grid)."""


@dataclass(frozen=True)
class SimConfig:
    num_envs: int = 16
    belief: bool = True
    """False: the 'without belief' ablation: no filter; raw latest readings, dead reckoning, raw messages."""
    dgc: bool = True
    """False: the 'without geometric control' ablation: actions are raw (accel m/s^2, curvature 1/m)."""
    lane_keeping_assist: bool = True
    """Add `shared.features.lane_keeping_accel` to the lateral action (the car does the same)."""
    randomize: bool = True
    randomization: Randomization = field(default_factory=Randomization)
    sensor_noise_rel: float = 0.3
    """Domain randomization: each env's range noise scaled by U(1 - x, 1 + x)."""
    delay_rel: float = 0.2
    """Domain randomization: each env's mean comm delay scaled by U(1 - x, 1 + x)."""
    sensors: SensorConfig = field(default_factory=SensorConfig)
    comm: comms.CommConfig | None = None
    """None: CommConfig with the scenario's radio range."""
    comm_overrides: dict[str, float] = field(default_factory=dict)
    """CommConfig fields replaced on top of `comm` (e.g. {"delay_mean_s": 0.1, "loss": 0.2}); unknown names are
    errors."""
    rewards: RewardWeights | None = None
    """None: RewardWeights with the scenario's spacing mode."""
    reward_overrides: dict[str, float] = field(default_factory=dict)
    """RewardWeights fields replaced on top of `rewards` (e.g. {"collision": 50.0}); unknown names are errors."""
    terminate_on_collision: bool = True
    k_near: int = 4
    """Near cars checked for contact."""
    exact_range_model: bool = False
    """Filter range updates with hx_ranges against every candidate (exact, ~10x the cost) instead of
    the data-associated model (`belief_filter.associate`)."""
    humans_broadcast: bool = True
    """Human-driven cars carry a V2V beacon (their position is broadcast; they still drive by IDM). False: they
    are silent and the connected cars know of them only through their range finders."""
    compile: bool = False
    """torch.compile the ray casts (truth, the filter's data association), the filter's predict and update
    steps (the range model traced into the update) and the observations; eager if compiling fails."""
    seed: int = 0
    device: str = "cpu"

    def validate(self, num_agents: int) -> None:
        if self.num_envs < 1:
            raise ValueError(f"SimConfig.num_envs must be >= 1, got {self.num_envs}")
        if num_agents < 2:
            raise ValueError(f"the fleet simulator needs at least 2 agents, got {num_agents}")
        for name in ("sensor_noise_rel", "delay_rel"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"SimConfig.{name} must be in [0, 1), got {getattr(self, name)}")
        self.sensors.validate()
        if self.comm is not None:
            self.comm.validate()


@dataclass
class SimState:
    """Everything that changes, batched over envs (dataclass of tensors)."""

    z: torch.Tensor
    """[E, N, 5] true track-frame state."""
    route: torch.Tensor
    accel: torch.Tensor
    """[E, N] along-track acceleration of the last step (for jerk)."""
    nu: torch.Tensor
    """[E, N, 2] last applied virtual control."""
    u: torch.Tensor
    """[E, N, 2] last actuator command."""
    t: torch.Tensor
    """[E] steps into the episode."""
    human: torch.Tensor
    scripted: torch.Tensor
    mean: torch.Tensor
    """[E, N, 5] belief mean (or the raw estimate without belief)."""
    cov: torch.Tensor
    """[E, N, 5, 5]"""
    ranges: torch.Tensor
    """[E, N, B] latest ultrasonic readings."""
    wall_front: torch.Tensor
    """[E, N] front range the belief expects from the walls."""
    range_closing: torch.Tensor
    imu_bias: torch.Tensor
    noise_scale: torch.Tensor
    """[E, 1] per-env range noise scale."""
    delay_scale: torch.Tensor
    """[E] per-env comm delay scale."""
    human_noise: torch.Tensor
    """[E, N] standard normal for the humans' acceleration noise of the coming step."""
    ep_return: torch.Tensor
    ep_collisions: torch.Tensor


class FleetEnv:
    """The VecEnv of `trainer.env_api` on one scenario (see the module docstring)."""

    def __init__(self, scenario: Scenario | str = "testbed", config: SimConfig | None = None,
                 **scenario_kwargs) -> None:
        self.scenario = registry.make(scenario, **scenario_kwargs) if isinstance(scenario, str) else scenario
        if not isinstance(scenario, str) and scenario_kwargs:
            raise TypeError(f"scenario kwargs {sorted(scenario_kwargs)} given with a Scenario instance")
        self.config = config or SimConfig()
        sc, cfg = self.scenario, self.config
        cfg.validate(sc.num_agents)
        self.device = torch.device(cfg.device)
        self.num_envs, self.num_agents = cfg.num_envs, sc.num_agents
        self.obs_dim, self.action_dim = LAYOUT.size, 2
        self.state_dim = STATE_FEATURES * self.num_agents + 1
        self.comm = cfg.comm or comms.CommConfig(range_m=sc.comm_range_m)
        unknown_comm = set(cfg.comm_overrides) - {f.name for f in dataclasses.fields(comms.CommConfig)}
        if unknown_comm:
            raise ValueError(f"unknown radio settings {sorted(unknown_comm)}; known: "
                             f"{[f.name for f in dataclasses.fields(comms.CommConfig)]}")
        self.comm = dataclasses.replace(self.comm, **cfg.comm_overrides)
        self.comm.validate()
        self.weights = cfg.rewards or RewardWeights(two_sided_spacing=sc.two_sided_spacing)
        unknown = set(cfg.reward_overrides) - {f.name for f in dataclasses.fields(RewardWeights)}
        if unknown:
            raise ValueError(f"unknown reward weights {sorted(unknown)}; known: "
                             f"{[f.name for f in dataclasses.fields(RewardWeights)]}")
        self.weights = dataclasses.replace(self.weights, **cfg.reward_overrides)
        self.routes = RouteMap(sc, self.device)
        self.table = conflict_table(sc, self.device)
        self.nominal = sc.vehicle
        self.mounts = mounts_for(sc.vehicle)
        self.walls = scenario_walls(sc)
        self.wall_index = WallIndex(sc, self.walls, self.mounts, self.device)
        self.ctrl = sc.control_params()
        """The classical controllers' and crossing parameters (`shared.params`, exported with the policy)."""
        self.zone_m = self.ctrl.zone_m
        """A car this far past a conflict point still occupies it."""
        self.consts = RewardConsts(
            dt_s=sc.dt_s, target_speed_mps=sc.target_speed_mps, standstill_m=sc.standstill_m,
            time_headway_s=sc.time_headway_s, length_m=sc.vehicle.length_m, width_m=sc.vehicle.width_m,
            jerk_scale_mps3=sc.vehicle.max_accel_mps2 / 0.5, proximity_m=2.0 * sc.vehicle.length_m)
        if cfg.dgc:
            scale = [sc.vehicle.max_accel_mps2, 0.5 * sc.vehicle.max_accel_mps2]
        else:
            scale = [sc.vehicle.max_accel_mps2, float(np.tan(sc.vehicle.max_steer_rad) / sc.vehicle.wheelbase_m)]
        self.action_scale = torch.tensor(scale, device=self.device)
        self.range_period = max(1, int(round(1.0 / (cfg.sensors.range_rate_hz * sc.dt_s))))
        self.depth = self.comm.depth(sc.dt_s)
        self.range_var = (NOISE.range_std_m ** 2)
        self._clean_ranges = _maybe_compiled(self._clean_ranges_of, cfg.compile)
        self._associate = _maybe_compiled(self._association_of, cfg.compile)
        self._predict = _maybe_compiled(bf.predict, cfg.compile)
        self._update = _maybe_compiled(bf.update, cfg.compile)  # with the range model traced into it
        self._build_obs = _maybe_compiled(observe.build, cfg.compile)
        self.tick = 0
        self.stage_times: StageTimes | None = None
        """Set to a `StageTimes` to time the stages of `step` (profiling; None: untimed)."""
        self.reset(cfg.seed)

    # ---------------------------------------------------------------- reset

    def reset(self, seed: int | None = None) -> Observation:
        if seed is not None:
            self.np_rng = np.random.default_rng(seed)
            self.gen = torch.Generator(device=self.device).manual_seed(seed)
        self.tick = 0
        self.comm_state = comms.empty(self.num_envs, self.num_agents, self.depth, self.device)
        self.state, self.params = self._fresh(self.num_envs)
        self.horizon = torch.full((self.num_envs,), self.scenario.horizon_steps, dtype=torch.long, device=self.device)
        """[E] the step at which each env's current episode is truncated (the scenario's horizon, or `stagger`'s)"""
        mask = ~(self.state.human | self.state.scripted)
        if hasattr(self, "learning_mask"):
            self.learning_mask.copy_(mask)  # in place: callers may hold the tensor
        else:
            self.learning_mask = mask
        self._after_state_change()
        return Observation(self._observe(), self.global_state())

    def _fresh(self, count: int):
        """A SimState and true parameters for `count` new episodes."""
        sc, cfg, dev = self.scenario, self.config, self.device
        shape = (count, self.num_agents)
        spawn = sc.spawn(self.np_rng, count)
        params = (randomize(sc.vehicle, self.np_rng, shape, cfg.randomization) if cfg.randomize
                  else randomize(sc.vehicle, self.np_rng, shape, Randomization(0.0, 0.0, 0.0)))
        params = torch_params(params, dev)
        f32 = {"dtype": torch.float32, "device": dev}
        z = torch.zeros(*shape, 5, **f32)
        z[..., 0] = torch.as_tensor(spawn.s_m, **f32)
        z[..., 3] = torch.as_tensor(spawn.speed_mps, **f32)
        std = torch.tensor(INITIAL_STD, **f32)
        mean = z + std * torch.randn(*shape, 5, generator=self.gen, **f32)
        rel = lambda x, size: torch.empty(size, **f32).uniform_(1.0 - x, 1.0 + x, generator=self.gen)  # noqa: E731
        state = SimState(
            z=z, route=torch.as_tensor(spawn.route, dtype=torch.long, device=dev),
            accel=torch.zeros(shape, **f32), nu=torch.zeros(*shape, 2, **f32),
            u=torch.stack([z[..., 3], torch.zeros(shape, **f32)], dim=-1), t=torch.zeros(count, dtype=torch.long,
                                                                                       device=dev),
            human=torch.as_tensor(spawn.human, device=dev), scripted=torch.as_tensor(spawn.scripted, device=dev),
            mean=mean, cov=torch.diag_embed((std ** 2).expand(*shape, 5)).clone(),
            ranges=torch.full((*shape, len(self.mounts)), ULTRASONIC_MAX_M, **f32),
            wall_front=torch.full(shape, ULTRASONIC_MAX_M, **f32), range_closing=torch.zeros(shape, **f32),
            imu_bias=cfg.sensors.gyro_bias_radps * torch.randn(*shape, generator=self.gen, **f32),
            noise_scale=rel(cfg.sensor_noise_rel, (count, 1)), delay_scale=rel(cfg.delay_rel, (count,)),
            human_noise=torch.randn(*shape, generator=self.gen, **f32),
            ep_return=torch.zeros(count, **f32), ep_collisions=torch.zeros(count, **f32),
        )
        return state, params

    def _reset_envs(self, done: torch.Tensor) -> None:
        idx = torch.nonzero(done).squeeze(-1)
        if idx.numel() == 0:
            return
        new, params = self._fresh(int(idx.numel()))
        for name in SimState.__dataclass_fields__:
            getattr(self.state, name)[idx] = getattr(new, name)
        for name in params.__dataclass_fields__:
            value = getattr(self.params, name)
            if isinstance(value, torch.Tensor):
                value[idx] = getattr(params, name)
        comms.forget(self.comm_state, done)
        self.horizon[idx] = self.scenario.horizon_steps
        self.learning_mask.copy_(~(self.state.human | self.state.scripted))  # in place: callers may hold it

    # ---------------------------------------------------------------- the API

    def stagger(self, fractions: torch.Tensor) -> None:
        """Truncate each env's current episode at `fractions[e]` (in (0, 1]) of the horizon instead of at its end;
        the episodes after it run the whole horizon. A trainer that starts every env at once otherwise sees them
        all at the same time of their episodes in every rollout, and fits one phase of the episode per update."""
        fractions = torch.as_tensor(fractions, dtype=torch.float32, device=self.device)
        if fractions.shape != (self.num_envs,) or not bool(((fractions > 0) & (fractions <= 1)).all()):
            raise ValueError(f"stagger needs [{self.num_envs}] fractions in (0, 1], got shape "
                             f"{tuple(fractions.shape)}")
        steps = (fractions * self.scenario.horizon_steps).round().long().clamp(min=1)
        self.horizon = torch.maximum(steps, self.state.t + 1)

    def default_actions(self) -> torch.Tensor:
        """Hold speed and lane: zero virtual acceleration (the assist keeps the lane when on)."""
        act = torch.zeros(self.num_envs, self.num_agents, 2, device=self.device)
        if not self.config.lane_keeping_assist:
            act[..., 1] = self._assist_lateral(self.state.mean, raw=not self.config.dgc)
            if not self.config.dgc:
                act[..., 1] = act[..., 1] + self.routes.curvature(self.state.mean[..., 0], self.state.route)
        return act

    def upstream(self, hops: int) -> torch.Tensor:
        """[E, N, N] bool: row i holds car i and every car within `hops` cars behind it in its lane (following it,
        or following one that does, ...): the cars its driving reaches first. From the true context of the step
        about to be taken (training only; the car never sees it)."""
        if hops < 0:
            raise ValueError(f"hops must be >= 0, got {hops}")
        ctx = self.ctx
        n = self.num_agents
        eye = torch.eye(n, dtype=torch.bool, device=self.device).expand(self.num_envs, n, n)
        # follows[e, i, j]: j's car ahead is i
        follows = (ctx.leader.unsqueeze(1) == torch.arange(n, device=self.device).view(1, n, 1)) \
            & ctx.leader_present.unsqueeze(1) & ~eye
        reach, frontier = eye.clone(), eye.float()
        for _ in range(hops):
            frontier = (frontier @ follows.float()).clamp(max=1.0)
            reach |= frontier > 0
        return reach

    def _stage(self, name: str):
        return (self.stage_times or untimed)(name)

    def step(self, actions: torch.Tensor) -> StepResult:
        st, sc = self.state, self.scenario
        self._check_actions(actions)
        with self._stage("commands"):
            nu, u = self._commands(actions)
        with self._stage("dynamics"):
            z_next = advance(st.z, st.route, u, self.params, self.routes, sc.dt_s, sc.substeps)
        with self._stage("rewards"):
            reward, ev = step_rewards(st.z, z_next, st.accel, st.route, self.ctx, self.routes, self.consts,
                                      self.weights)
            team = reward.mean(-1)
            info = self._info(ev)
        st.z, st.accel, st.nu, st.u = z_next, ev["accel"], nu, u
        st.t += 1
        st.ep_return += team
        st.ep_collisions += info["collisions"]
        self.tick += 1
        self._respawn_exits()
        self._sense_and_believe()
        st.human_noise = torch.randn(st.human_noise.shape, generator=self.gen, device=self.device)
        truncated = st.t >= self.horizon
        terminated = ev["collided"].any(-1) if self.config.terminate_on_collision else torch.zeros_like(truncated)
        done = truncated | terminated
        info["private_cost"] = ev["private"]
        info["reward_terms"] = ev["terms"]
        info["terminated"] = terminated
        info["truncated"] = truncated & ~terminated
        if bool(done.any()):  # the true last observation, before the reset replaces it (bootstrap on truncation)
            info["final_obs"], info["final_state"] = self._observe(), self.global_state()
        info["final_return"] = torch.where(done, st.ep_return, torch.zeros_like(team))
        info["final_length"] = torch.where(done, st.t.float(), torch.zeros_like(team))
        info["final_collisions"] = torch.where(done, st.ep_collisions, torch.zeros_like(team))
        with self._stage("resets"):
            self._reset_envs(done)
        with self._stage("context"):
            self._after_state_change()
        with self._stage("observations"):
            obs, state = self._observe(), self.global_state()
        return StepResult(obs, state, reward, team, done, info)

    def coalition_values(self, actions: torch.Tensor, coalitions: torch.Tensor) -> torch.Tensor:
        """[E, C] team reward of the step had only each coalition's members taken `actions` (no state change)."""
        st, sc = self.state, self.scenario
        self._check_actions(actions)
        if coalitions.shape[0] != self.num_envs or coalitions.shape[-1] != self.num_agents or coalitions.dim() != 3:
            raise ValueError(f"coalitions must be [E={self.num_envs}, C, N={self.num_agents}] bool, "
                             f"got {tuple(coalitions.shape)}")
        _, u_own = self._commands(actions)
        _, u_def = self._commands(self.default_actions())
        both = torch.cat([u_own, u_def], dim=0)
        z2 = advance(st.z.repeat(2, 1, 1), st.route.repeat(2, 1), both, _repeat_params(self.params, 2),
                     self.routes, sc.dt_s, sc.substeps)
        e = self.num_envs
        z_own, z_def = z2[:e], z2[e:]
        member = coalitions.bool()
        z_c = torch.where(member.unsqueeze(-1), z_own.unsqueeze(1), z_def.unsqueeze(1))  # [E, C, N, 5]
        poses = self.routes.pose(z2, st.route.repeat(2, 1))  # world poses once per agent and action
        pose = tuple(torch.where(member, p[:e].unsqueeze(1), p[e:].unsqueeze(1)) for p in poses)
        reward, _ = step_rewards(st.z, z_c, st.accel, st.route, self.ctx, self.routes, self.consts, self.weights,
                                 pose)
        return reward.mean(-1)

    # ---------------------------------------------------------------- internals

    def _check_actions(self, actions: torch.Tensor) -> None:
        want = (self.num_envs, self.num_agents, self.action_dim)
        if tuple(actions.shape) != want:
            raise ValueError(f"actions must be {want}, got {tuple(actions.shape)}")

    def _assist_lateral(self, z: torch.Tensor, raw: bool) -> torch.Tensor:
        """Lane-keeping lateral virtual control (raw=True: as a curvature correction for the no-DGC ablation)."""
        lateral = shared_controllers.lane_keeping(z, self.nominal.ref_offset_m, self.ctrl)
        if not raw:
            return lateral
        return lateral / torch.clamp(z[..., 3], min=0.2) ** 2

    def _controlled_nu(self) -> torch.Tensor:
        """Virtual controls of humans (IDM + FCFS on the truth) and scripted cars (speed profile)."""
        st, sc, ctx = self.state, self.scenario, self.ctx
        v = st.z[..., 3]
        lane_s = self.routes.lane_s(st.z[..., 0], st.route)
        gap = self.routes.wrap_delta(gather_agents(lane_s, ctx.leader) - lane_s) - sc.vehicle.length_m
        closing = v - gather_agents(v, ctx.leader)
        gap, closing, present = fcfs_terms(v, gap, closing, ctx.leader_present, ctx.conflict_dist,
                                           ctx.partner_dist, gather_agents(v, ctx.partner), ctx.partner_present,
                                           self.ctrl)
        idm = sc.idm
        along = features.idm_accel(gap, v, closing, present.float(), idm.desired_speed_mps, idm.time_headway_s,
                                   idm.standstill_m, idm.max_accel_mps2, idm.comfort_decel_mps2, idm.exponent)
        safe = along
        along = along + idm.accel_noise_mps2 * st.human_noise
        if bool(st.scripted.any()):
            t_s = (st.t.float() * sc.dt_s).cpu().numpy()
            profile = torch.as_tensor(sc.scripted_speed(t_s), dtype=torch.float32, device=self.device)
            scripted = torch.minimum(features.cruise_accel(v, profile.unsqueeze(-1), 2.0), safe)
            along = torch.where(st.scripted, scripted, along)
        along = along.clamp(-sc.vehicle.max_accel_mps2, sc.vehicle.max_accel_mps2)
        return torch.stack([along, self._assist_lateral(st.z, raw=False)], dim=-1)

    def _commands(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(applied virtual control, actuator command) [E, N, 2] for the learners' physical actions."""
        st, cfg = self.state, self.config
        learner = self.learning_mask.unsqueeze(-1)
        ctrl_nu = self._controlled_nu()
        u_ctrl = command(ctrl_nu, st.z, st.route, self.nominal, self.routes, dgc=True)
        act = actions
        if cfg.lane_keeping_assist:
            assist = self._assist_lateral(st.mean, raw=not cfg.dgc)
            if not cfg.dgc:
                assist = assist + self.routes.curvature(st.mean[..., 0], st.route)
            act = torch.stack([actions[..., 0], actions[..., 1] + assist], dim=-1)
        u_learn = command(act, st.mean, st.route, self.nominal, self.routes, dgc=cfg.dgc)
        return torch.where(learner, act, ctrl_nu), torch.where(learner, u_learn, u_ctrl)

    def _after_state_change(self) -> None:
        st = self.state
        self.ctx: Context = build_context(st.z, st.route, self.routes, self.table, self.config.k_near, self.zone_m)

    def _respawn_exits(self) -> None:
        """Open routes: a car near its route's end re-enters at the start (continuous arrivals)."""
        if self.scenario.closed:
            return
        st = self.state
        out = st.z[..., 0] > self.routes.length[st.route] - self.scenario.exit_margin_m
        if not bool(out.any()):
            return
        start = torch.as_tensor(self.scenario.respawn_s(st.route.cpu().numpy()), dtype=torch.float32,
                                device=self.device)
        # Enter behind the last car already queued on the route, if that one is close to the start.
        s_masked = torch.where(out, torch.full_like(st.z[..., 0], BIG_M), st.z[..., 0])
        same = st.route.unsqueeze(-1) == st.route.unsqueeze(-2)
        last = torch.where(same, s_masked.unsqueeze(-2), torch.full_like(same, BIG_M, dtype=torch.float32)).amin(-1)
        spacing = self.scenario.standstill_m + self.scenario.vehicle.length_m + self.scenario.time_headway_s * \
            self.scenario.target_speed_mps
        entry = torch.minimum(start, last - spacing).clamp(min=0.0)
        dz = torch.stack([entry - st.z[..., 0], -st.z[..., 1], -st.z[..., 2], torch.zeros_like(entry),
                          -st.z[..., 4]], dim=-1)
        st.z = torch.where(out.unsqueeze(-1), st.z + dz, st.z)
        st.mean = torch.where(out.unsqueeze(-1), st.mean + dz, st.mean)
        st.accel = torch.where(out, torch.zeros_like(st.accel), st.accel)

    def _sense_and_believe(self) -> None:
        st, sc, cfg = self.state, self.scenario, self.config
        e, n = self.num_envs, self.num_agents
        f32 = {"dtype": torch.float32, "device": self.device}
        now = st.t.float() * sc.dt_s
        imu = imu_reading(st.z, st.u, self.params, st.imu_bias, torch.randn(e, n, 3, generator=self.gen, **f32),
                          cfg.sensors)
        range_due = self.tick % self.range_period == 0
        if range_due:
            with self._stage("sensing_ranges"):
                self._sense_ranges()
        with self._stage("comms_receive"):
            comms.receive(self.comm_state, now, self._slot_order())
            view = observe.neighbour_view(self.comm_state.held_msg, self.comm_state.held_stamp, now, cfg.belief)
        if cfg.belief:
            self._filter(imu, range_due, view)
        else:
            with self._stage("dead_reckoning"):
                self._dead_reckon(imu)
        with self._stage("comms_send"):
            self._broadcast(now)

    def _sense_ranges(self) -> None:
        """The ultrasonic readings of this range tick: the truth cast, noise, dropouts, the front closing rate."""
        st, sc, cfg = self.state, self.scenario, self.config
        f32 = {"dtype": torch.float32, "device": self.device}
        clean = self._clean_ranges(st.z, st.route, self.params.length_m, self.params.width_m)
        dropped = torch.rand(clean.shape, generator=self.gen, **f32) < cfg.sensors.range_dropout
        noise = torch.randn(clean.shape, generator=self.gen, **f32) * st.noise_scale.unsqueeze(-1)
        reading = noisy_ranges(clean, noise, dropped, cfg.sensors.range_noise_m)
        front_old = st.ranges[..., observe.FRONT]
        front_new = reading[..., observe.FRONT]
        both = (front_old < ULTRASONIC_MAX_M) & (front_new < ULTRASONIC_MAX_M)
        period = self.range_period * sc.dt_s
        st.range_closing = torch.where(both, (front_old - front_new) / period, torch.zeros_like(front_new))
        st.ranges = reading

    def _clean_ranges_of(self, z: torch.Tensor, route: torch.Tensor, length_m: torch.Tensor,
                         width_m: torch.Tensor) -> torch.Tensor:
        """Noise-free ranges [E, N, B] of the true poses against each beam's candidate walls and the nearest cars
        (one function, so that SimConfig.compile compiles the lookups with the cast)."""
        x, y, heading = self.routes.pose(z, route)
        near, _ = nearest(x, y, min(self.config.sensors.near_cars, self.num_agents - 1))
        return true_ranges(x, y, heading, self.wall_index.beam_candidates(z[..., 0], route), near, length_m,
                           width_m, self.mounts, self.config.sensors.rays_per_beam)

    def _association_of(self, mean: torch.Tensor, route: torch.Tensor, view: observe.View):
        """The range model's data association at the belief mean (`belief_filter.associate`) against the
        candidate walls (per beam, or every beam's with `exact_range_model`) and the known cars' footprints.
        Returns (segments, associated segments, hit, the front range the walls alone give, on_car: the believed
        car ahead is nearer than those walls, so the front beam measures it)."""
        cfg = self.config
        index = self.wall_index
        walls = (index.candidates if cfg.exact_range_model else index.beam_candidates)(mean[..., 0], route)
        segs = walls  # [E, N, K] (every beam's) or [E, N, B, K_b] (per beam)
        if cfg.sensors.near_cars > 0:
            cars = self._known_car_edges(mean, route, view)
            segs = tuple(torch.cat([w, c.unsqueeze(-2).expand(*w.shape[:-1], c.shape[-1]) if w.dim() > c.dim()
                                    else c], dim=-1) for w, c in zip(walls, cars, strict=True))
        assoc, hit, wall_ranges = bf.associate(mean, self.routes, route, segs, self.mounts,
                                               cfg.sensors.rays_per_beam, walls=walls[0].shape[-1])
        wall_front = wall_ranges[..., observe.FRONT]
        routes = self.routes
        _, present, centre = leaders(routes.lane_s(mean[..., 0], route), routes.lane[route],
                                     routes.lane_s(view.mean[..., 0], view.route), routes.lane[view.route],
                                     view.valid, routes)
        return segs, assoc, hit, wall_front, present & (centre - self.scenario.vehicle.length_m < wall_front)

    def _filter(self, imu: torch.Tensor, range_due: bool, view: observe.View) -> None:
        """The car's filter steps (`vehicle.brain`): predict, the IMU, then the ranges against the walls and the
        known cars' footprints, the front beam left out where the believed car ahead is nearer than the wall it
        would see (it measures that car: the own pose comes from the own sensors)."""
        st, sc = self.state, self.scenario
        lap = self.routes.lap_m
        with self._stage("filter_predict"):
            b = self._predict(bf.Belief(st.mean, st.cov), st.u, sc.dt_s, self.nominal, self.routes, st.route)
        with self._stage("filter_imu"):
            b, _ = self._update(b, imu, bf.imu_model(st.u, self.nominal), bf.imu_variance(NOISE, imu.device), lap)
        if range_due:
            b = self._range_update(b, view)
        st.mean, st.cov = b.mean, b.cov

    def _range_update(self, b: bf.Belief, view: observe.View) -> bf.Belief:
        """The range beams' update of belief b (see `_filter`)."""
        st, cfg = self.state, self.config
        rays, exact = cfg.sensors.rays_per_beam, cfg.exact_range_model
        with self._stage("association"):
            segs, assoc, hit, st.wall_front, on_car = self._associate(b.mean, st.route, view)
        with self._stage("filter_ranges"):
            if exact:
                hx = bf.full_range_model(self.routes, st.route, segs, self.mounts, rays)
            else:
                hx = bf.range_model(self.routes, st.route, assoc, hit, self.mounts, rays)
            valid = torch.ones_like(st.ranges, dtype=torch.bool)
            valid[..., observe.FRONT] = ~on_car
            rvar = torch.full_like(st.ranges, self.range_var)
            b, _ = self._update(b, st.ranges, hx, rvar, self.routes.lap_m, valid=valid, per_component_gate=True,
                                max_spread=AMBIGUOUS_RANGE_STD_M)
        return b

    def _known_car_edges(self, mean: torch.Tensor, route: torch.Tensor, view: observe.View):
        """Footprint edges [E, N, 4K] of the K nearest cars known from messages (`shared.estimation`)."""
        k = min(self.config.sensors.near_cars, self.num_agents - 1)
        x, y, _ = self.routes.pose(mean, route)
        ox, oy, oh = self.routes.pose(view.mean, view.route)
        return estimation.known_car_segments(x, y, ox, oy, oh, view.valid, k, self.nominal.length_m,
                                             self.nominal.width_m)

    def _dead_reckon(self, imu: torch.Tensor) -> None:
        """Without belief: speed integrated from the accelerometer, yaw rate from the gyro, offset from side ranges."""
        st, sc = self.state, self.scenario
        ell = self.nominal.ref_offset_m
        gyro = imu[..., 2]
        v = st.mean[..., 3] + (imu[..., 0] + ell * gyro * gyro) * sc.dt_s
        s = st.mean[..., 0] + v * sc.dt_s
        if self.routes.lap_m is not None:
            s = torch.remainder(s, self.routes.lap_m)
        left, right = st.ranges[..., observe.LEFT], st.ranges[..., observe.RIGHT]
        sides_ok = (left < ULTRASONIC_MAX_M) & (right < ULTRASONIC_MAX_M)
        d = torch.where(sides_ok, 0.5 * (right - left), st.mean[..., 1])
        st.mean = torch.stack([s, d, torch.zeros_like(s), v, gyro], dim=-1)
        st.cov = torch.zeros_like(st.cov)

    def _slot_order(self) -> list[int]:
        head = self.tick % self.depth
        return [(head + 1 + k) % self.depth for k in range(self.depth)]

    def _broadcast(self, now: torch.Tensor) -> None:
        st = self.state
        e, n, k = self.num_envs, self.num_agents, self.comm.k_hop
        f32 = {"dtype": torch.float32, "device": self.device}
        x, y, _ = self.routes.pose(st.z, st.route)
        connected = torch.ones_like(st.human) if self.config.humans_broadcast else ~st.human
        count = comms.hops(x, y, connected, self.comm)
        normal = comms.truncnorm_resample(torch.randn(e, n, n, k, generator=self.gen, **f32), self.comm)
        uniform = torch.rand(e, n, n, k, generator=self.gen, **f32)
        delay = comms.link_delays(count, normal, uniform, self.comm, st.delay_scale)
        var = torch.diagonal(st.cov, dim1=-2, dim2=-1)
        msg = torch.cat([st.mean, var, st.route.unsqueeze(-1).float(), st.nu[..., :1]], dim=-1)
        comms.send(self.comm_state, self.tick % self.depth, now, msg, delay)

    def _observe(self) -> torch.Tensor:
        st, sc = self.state, self.scenario
        now = st.t.float() * sc.dt_s
        view = observe.neighbour_view(self.comm_state.held_msg, self.comm_state.held_stamp, now, self.config.belief)
        std = torch.sqrt(torch.diagonal(st.cov, dim1=-2, dim2=-1).clamp(min=0.0))
        return self._build_obs(st.mean, std, st.route, st.ranges, st.wall_front, st.range_closing, view, st.nu,
                               sc.target_speed_mps, sc.vehicle.length_m, self.nominal.ref_offset_m, self.routes,
                               self.table, self.zone_m, NOISE.range_std_m)

    def global_state(self) -> torch.Tensor:
        """[E, 9 N + 1] truth for the centralized critic: per agent x, y (/ lap or route scale), cos, sin of the
        heading, v / v_target, yaw rate, d / half lane width, human, scripted; then the episode fraction."""
        st, sc = self.state, self.scenario
        x, y, heading = self.routes.pose(st.z, st.route)
        scale = max(float(self.routes.length.max()) / (2.0 * np.pi), 1.0)
        per = torch.stack([x / scale, y / scale, torch.cos(heading), torch.sin(heading),
                           st.z[..., 3] / sc.target_speed_mps, st.z[..., 4], st.z[..., 1] / self.routes.half_width[
                               st.route], st.human.float(), st.scripted.float()], dim=-1)
        frac = (st.t.float() / sc.horizon_steps).unsqueeze(-1)
        return torch.cat([per.reshape(self.num_envs, -1), frac], dim=-1)

    def _info(self, ev: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        ctx = self.ctx
        both_in = (ctx.conflict_dist.abs() < self.zone_m) & ctx.partner_present & (ctx.partner_dist.abs() < self.zone_m)
        present = ctx.leader_present
        spacing = torch.where(present, ev["spacing_error"].abs(), torch.zeros_like(ev["gap"]))
        return {
            "collisions": ev["collided"].float().sum(-1),
            "car_contacts": ev["car_contact"].float().sum(-1),
            "wall_contacts": ev["wall_contact"].float().sum(-1),
            "conflict_violations": both_in.float().sum(-1) / 2.0,
            "j_safe": ev["j_safe"].mean(-1),
            "mean_speed": self.state.z[..., 3].mean(-1),
            "spacing_error": spacing.sum(-1) / present.float().sum(-1).clamp(min=1.0),
        }


def _maybe_compiled(fn, enabled: bool):
    """fn compiled with torch.compile (static shapes), falling back to eager on the first failure."""
    if not enabled:
        return fn
    compiled = torch.compile(fn, dynamic=False)
    state = {"fn": compiled}

    def call(*args, **kwargs):
        try:
            return state["fn"](*args, **kwargs)
        except Exception as err:  # noqa: BLE001  (a missing compiler must not stop training)
            if state["fn"] is fn:
                raise
            warnings.warn(f"torch.compile failed for {fn.__name__} ({err}); running it eagerly", stacklevel=2)
            state["fn"] = fn
            return fn(*args, **kwargs)

    return call


def _repeat_params(params, times: int):
    out = {}
    for name in params.__dataclass_fields__:
        value = getattr(params, name)
        out[name] = value.repeat(times, 1) if isinstance(value, torch.Tensor) else value
    return type(params)(**out)
