"""Evaluation of a policy on a scenario: per-episode metrics and their aggregate.

A policy is a callable `obs [E, N, obs_dim] -> actions [E, N, action_dim]` in physical units:
a trained actor (`actor_policy`), an exported ONNX model run through onnxruntime (`onnx_policy`,
exactly what the car runs), or a classical controller of the simulator (`controller_policy`).
Episodes run `num_envs` at a time until `episodes` have finished; the env auto-resets.

Per episode: team return, collisions, steps, spacing-error RMS, lane deviation (mean, max |d|),
string stability (largest spacing-error gain along the platoon), crossing conflicts, minimum gap.
The trajectory metrics are computed from the true (s, d, speed) of every car with `shared.metrics`,
exactly as the HIL report computes them, so simulated and emulated runs compare figure for figure.
They need a closed one-lane track (testbed, ring); elsewhere only the env's `info` figures are
reported. Intersection delay is not measured yet (no such figure from the simulator). Human-driven
cars are included in the fleet metrics, as on the HIL track.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from marlcc.shared import metrics
from marlcc.trainer.env_api import VecEnv
from marlcc.trainer.sim.controllers import controller_policy

Policy = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class FleetGeometry:
    """What the trajectory metrics need to know about the scenario (closed single-lane tracks)."""

    lap_m: float
    length_m: float
    standstill_m: float
    headway_s: float
    conflict_points: tuple[tuple[float, float], ...]
    zone_m: float


def fleet_geometry(env: VecEnv) -> FleetGeometry | None:
    """The geometry of a FleetEnv on a closed one-lane track; None elsewhere (metrics from `info` only)."""
    sc = getattr(env, "scenario", None)
    if sc is None or not getattr(sc, "closed", False):
        return None
    track = sc.routes[0]
    length = sc.vehicle.length_m
    return FleetGeometry(lap_m=track.length_m, length_m=length, standstill_m=sc.standstill_m,
                         headway_s=sc.time_headway_s, conflict_points=tuple(track.conflict_points),
                         zone_m=0.5 * (track.lane_width_m + length))


def fleet_truth(env: VecEnv) -> np.ndarray | None:
    """[E, N, 3] true (s, d, speed) of every car before the next step (FleetEnv), else None."""
    state = getattr(env, "state", None)
    z = getattr(state, "z", None)
    return None if z is None else z[..., [0, 1, 3]].detach().double().cpu().numpy()


def trajectory_metrics(truth: np.ndarray, geo: FleetGeometry) -> dict[str, Any]:
    """Fleet metrics of one episode's truth [T, N, 3] with the HIL report's definitions (shared.metrics)."""
    s, d, v = truth[..., 0], truth[..., 1], truth[..., 2]
    gap, _ = metrics.gaps_ahead(s, geo.lap_m, geo.length_m)
    err = metrics.spacing_error(gap, v, geo.standstill_m, geo.headway_s)
    gains = metrics.string_stability_gains(err, metrics.platoon_order(s[0], geo.lap_m))
    mean_dev, max_dev = metrics.lane_deviation(d)
    return {
        "spacing_error_rms_m": float(metrics.rms(err)),
        "control_error": metrics.finite_or_none(metrics.control_error(gap, v, geo.standstill_m, geo.headway_s)),
        "min_gap_m": metrics.finite_or_none(float(np.nanmin(gap))),
        "string_stability_max_gain": float(np.nanmax(gains)) if np.any(np.isfinite(gains)) else None,
        "lane_deviation_mean_m": mean_dev,
        "lane_deviation_max_m": max_dev,
        "crossing_conflicts": metrics.crossing_conflicts(s, geo.conflict_points, geo.lap_m, geo.zone_m),
        "mean_speed_mps": float(np.mean(v)),
    }


def actor_policy(actor: torch.nn.Module, action_scale: torch.Tensor) -> Policy:
    """The deterministic action of a trained actor, in physical units."""
    def act(obs: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return actor(obs).clamp(-1.0, 1.0) * action_scale
    return act


def noisy_actor_policy(actor, action_scale: torch.Tensor, hold_steps: int, seed: int) -> Policy:
    """The actor as it explores in training: its mean plus its own std times standard normal noise redrawn
    every `hold_steps` calls (`--noise-hold-steps`), through the safety layer, in physical units. Seeded."""
    if hold_steps < 1:
        raise ValueError(f"hold_steps must be >= 1, got {hold_steps}")
    gen = torch.Generator().manual_seed(seed)
    held: dict[str, Any] = {"noise": None, "age": hold_steps}

    def act(obs: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            dist = actor.dist(obs)
            if held["noise"] is None or held["age"] >= hold_steps or held["noise"].shape != dist.mean.shape:
                held["noise"], held["age"] = torch.randn(dist.mean.shape, generator=gen), 0
            held["age"] += 1
            action = dist.mean + dist.stddev * held["noise"] * actor.learned
            return actor.constrain(obs, action) * action_scale
    return act


def onnx_policy(path: str, action_scale: torch.Tensor | None = None) -> Policy:
    """An exported model through onnxruntime (layout-checked), in physical units."""
    from marlcc.shared import policy_meta
    from marlcc.trainer.export import load_policy

    session, scale = load_policy(path)
    scale_t = torch.tensor(scale) if action_scale is None else action_scale

    def act(obs: torch.Tensor) -> torch.Tensor:
        flat = obs.reshape(-1, obs.shape[-1]).numpy().astype(np.float32)
        out = session.run([policy_meta.OUTPUT_NAME], {policy_meta.INPUT_NAME: flat})[0]
        return torch.from_numpy(out).reshape(*obs.shape[:-1], -1) * scale_t
    return act


def onnx_barrier_policy(path: str) -> Policy:
    """The barrier baseline of an exported model: full along-track demand through the safety layer the model was
    trained behind (its training metadata's `safety_layer`), the lateral channel 0, in physical units. Where no
    env is at hand to build the layer from (the SUMO judge), this is `ppo.barrier_policy` for that model."""
    from marlcc.shared import policy_meta
    from marlcc.trainer.algos.ppo import SafetyLayer
    from marlcc.trainer.export import load_policy

    session, scale = load_policy(path)
    training = json.loads(session.get_modelmeta().custom_metadata_map.get(policy_meta.TRAINING, "{}"))
    config = training.get("safety_layer")
    if not isinstance(config, dict):
        raise ValueError(f"{path} was trained without a safety layer: it has no barrier baseline")
    layer = SafetyLayer(**config)
    scale_t = torch.tensor(scale)

    def act(obs: torch.Tensor) -> torch.Tensor:
        push = torch.zeros(*obs.shape[:-1], len(scale), dtype=obs.dtype)
        push[..., 0] = 1.0
        with torch.no_grad():
            return layer(obs, push) * scale_t
    return act


def run_episodes(env: VecEnv, policy: Policy, episodes: int, seed: int, max_steps: int = 100_000
                 ) -> list[dict[str, Any]]:
    """Run `policy` until `episodes` episodes have finished; one metrics dict per episode.

    Each dict: return (team), return_<term> (each reward term's share of it, where the env reports
    `info["reward_terms"]`: they sum to the return), steps, collisions (car-steps in collision), the env's `final_*`
    summaries, and the trajectory metrics of `trajectory_metrics` where the scenario allows them
    (else `spacing_error_rms_m` from the env's per-step fleet mean `info["spacing_error"]`).
    """
    E = env.num_envs
    geo = fleet_geometry(env)
    nxt = env.reset(seed=seed)
    ret = np.zeros(E)
    terms: dict[str, np.ndarray] = {}
    coll = np.zeros(E)
    steps = np.zeros(E, dtype=int)
    truth: list[list[np.ndarray]] = [[] for _ in range(E)]
    spacing: list[list[float]] = [[] for _ in range(E)]
    finished: list[dict[str, Any]] = []
    for _ in range(max_steps):
        before = fleet_truth(env) if geo is not None else None
        result = env.step(policy(nxt.obs))
        ret += result.team_reward.double().cpu().numpy()
        for name, value in result.info.get("reward_terms", {}).items():  # the team's share: mean over the cars
            terms[name] = terms.get(name, np.zeros(E)) + value.double().mean(-1).cpu().numpy()
        coll += result.info["collisions"].double().cpu().numpy()
        steps += 1
        fleet_spacing = result.info.get("spacing_error")
        for e in range(E):
            if before is not None:
                truth[e].append(before[e])
            if torch.is_tensor(fleet_spacing) and fleet_spacing.dim() == 1:
                spacing[e].append(float(fleet_spacing[e]))
        for e in torch.nonzero(result.done).flatten().tolist():
            ep: dict[str, Any] = {"return": float(ret[e]), "steps": int(steps[e]), "collisions": float(coll[e])}
            ep.update({f"return_{name}": float(t[e]) for name, t in terms.items()})
            ep.update({k: float(v[e]) for k, v in result.info.items()
                       if k.startswith("final_") and torch.is_tensor(v) and v.dim() == 1})
            if geo is not None and truth[e]:
                ep.update(trajectory_metrics(np.stack(truth[e]), geo))
            elif spacing[e]:
                ep["spacing_error_rms_m"] = float(metrics.rms(np.array(spacing[e])))
            finished.append(ep)
            ret[e], coll[e], steps[e], truth[e], spacing[e] = 0.0, 0.0, 0, [], []
            for t in terms.values():
                t[e] = 0.0
            if len(finished) >= episodes:
                return finished
        nxt = result
    raise RuntimeError(f"only {len(finished)} of {episodes} episodes finished in {max_steps} steps")


def aggregate(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean, median, min and max of every numeric metric, plus the collision-free fraction."""
    keys = sorted({k for ep in episodes for k, v in ep.items() if isinstance(v, int | float)})
    out: dict[str, Any] = {k: metrics.summarize(np.array([ep[k] for ep in episodes
                                                          if isinstance(ep.get(k), int | float)], dtype=float))
                           for k in keys}
    out["episodes"] = len(episodes)
    out["collision_free_episodes"] = sum(1 for ep in episodes if ep["collisions"] == 0)
    out["collisions_total"] = float(sum(ep["collisions"] for ep in episodes))
    return out


def evaluate_cli(ns: argparse.Namespace) -> dict[str, Any]:
    """`marlcc-train evaluate`: build the env and the policy from the command line, run, aggregate."""
    from marlcc.trainer.algos import ppo

    if ns.checkpoint is not None:
        ckpt = torch.load(ns.checkpoint, weights_only=False)
        trained = ppo.Args(**ckpt["args"])
        scenario = ns.scenario or trained.scenario
        no_belief, no_dgc = ns.no_belief or trained.no_belief, ns.no_dgc or trained.no_dgc
        source = str(ns.checkpoint)
    elif ns.onnx is not None:
        from marlcc.shared import policy_meta
        from marlcc.trainer.export import load_policy

        session, _ = load_policy(ns.onnx)
        meta = session.get_modelmeta().custom_metadata_map
        declared = policy_meta.interface(meta)
        scenario = ns.scenario or meta.get(policy_meta.SCENARIO, "testbed")
        no_belief = ns.no_belief or declared.observation_source == "raw"
        no_dgc = ns.no_dgc or declared.action_space == "raw"
        source = str(ns.onnx)
    else:
        scenario, no_belief, no_dgc, source = ns.scenario or "testbed", ns.no_belief, ns.no_dgc, ns.controller
    args = ppo.Args(scenario=scenario, num_envs=ns.num_envs, num_steps=1, total_env_steps=ns.num_envs,
                    num_agents=ns.num_agents, seed=ns.seed, no_belief=no_belief, no_dgc=no_dgc,
                    env_kwargs=ns.env_kwargs, comm=getattr(ns, "comm", {}) or {})
    env = ppo.make_env(args)
    stochastic = getattr(ns, "stochastic", False)
    if stochastic and ns.checkpoint is None:
        raise ValueError("--stochastic evaluates a checkpoint's exploring policy: give --checkpoint")
    if ns.checkpoint is not None:
        actor = ppo.actor_from_checkpoint(ckpt)
        if stochastic:
            policy = noisy_actor_policy(actor, env.action_scale, trained.noise_hold_steps, ns.seed)
            source += " (stochastic: the training noise)"
        else:
            policy = actor_policy(actor, env.action_scale)
    elif ns.onnx is not None:
        policy = onnx_policy(str(ns.onnx), env.action_scale)
    elif ns.controller == "barrier":
        headway = getattr(ns, "safety_headway_s", None)
        policy = ppo.barrier_policy(args if headway is None else ppo.Args(scenario=scenario, safety_headway_s=headway),
                                    env)
    else:
        policy = controller_policy(env, ns.controller)
    episodes = run_episodes(env, policy, ns.episodes, ns.seed)
    return {"policy": source, "scenario": scenario, "seed": ns.seed, "no_belief": no_belief, "no_dgc": no_dgc,
            "env_kwargs": ns.env_kwargs, "comm": getattr(ns, "comm", {}) or {},
            "aggregate": aggregate(episodes), "episodes": episodes}


def format_report(report: dict[str, Any]) -> str:
    agg = report["aggregate"]
    lines = [f"{report['policy']} on {report['scenario']}: {agg['episodes']} episodes, "
             f"{agg['collision_free_episodes']} collision-free, {agg['collisions_total']:g} collisions in total"]
    for key in ("return", "collisions", "steps", "spacing_error_rms_m", "control_error", "min_gap_m",
                "lane_deviation_mean_m", "lane_deviation_max_m", "string_stability_max_gain", "crossing_conflicts",
                "mean_speed_mps"):
        s = agg.get(key)
        if s and s["mean"] is not None:
            lines.append(f"  {key:<27} mean {s['mean']:10.4g}  median {s['median']:10.4g}  "
                         f"min {s['min']:10.4g}  max {s['max']:10.4g}")
        else:
            lines.append(f"  {key:<27} n/a")
    shares = {k.removeprefix("return_"): v["mean"] for k, v in agg.items()
              if k.startswith("return_") and isinstance(v, dict) and v.get("mean") is not None}
    if shares:
        lines.append("  return by reward term (mean): "
                     + ", ".join(f"{name} {value:+.1f}" for name, value in shares.items()))
    return "\n".join(lines)

