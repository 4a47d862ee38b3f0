"""Evaluation of a policy on a scenario: per-episode metrics and their aggregate.

A policy is a callable `obs [E, N, obs_dim] -> actions [E, N, action_dim]` in physical units:
a trained actor (`actor_policy`), an exported ONNX model run through onnxruntime (`onnx_policy`,
exactly what the car runs), or a classical controller of the simulator (`controller_policy`).
Episodes run `num_envs` at a time until `episodes` have finished; the env auto-resets.

Per episode: team return, collisions, steps, spacing-error RMS, lane deviation (mean, max |d|),
string stability (largest spacing-error gain along the platoon), intersection delay. Trajectory
metrics use `shared.metrics` on the per-step `info` the simulator reports (`spacing_error`,
`lateral_offset` [E, N]), so the HIL report and this evaluation share the definitions; a metric
the scenario does not report is None. Human-driven cars are included in the fleet metrics.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from marlcc.shared import metrics
from marlcc.trainer.env_api import VecEnv

Policy = Callable[[torch.Tensor], torch.Tensor]
TRAJECTORY_KEYS = ("spacing_error", "lateral_offset", "intersection_delay")
"""Per-step info entries [E, N] recorded along each episode when the simulator reports them."""


def actor_policy(actor: torch.nn.Module, action_scale: torch.Tensor) -> Policy:
    """The deterministic action of a trained actor, in physical units."""
    def act(obs: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return actor(obs).clamp(-1.0, 1.0) * action_scale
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


def controller_policy(env: VecEnv, name: str) -> Policy:
    """A classical controller of the simulator (reads the env's own state, ignores obs)."""
    fn = getattr(env, "controller_actions", None)
    if fn is None:
        raise ValueError(f"this simulator has no classical controllers (env.controller_actions) for {name!r}")
    return lambda obs: fn(name)


def _episode_summary(ret: float, steps: int, collisions: float, traj: dict[str, list[np.ndarray]],
                     final: dict[str, float]) -> dict[str, Any]:
    out: dict[str, Any] = {"return": ret, "steps": steps, "collisions": collisions}
    spacing = np.stack(traj["spacing_error"]) if traj.get("spacing_error") else None  # [T, N]
    out["spacing_error_rms_m"] = float(metrics.rms(spacing)) if spacing is not None else None
    if spacing is not None and spacing.shape[1] > 1:
        # platoon order: agents in index order follow each other (the simulator numbers cars along the lane)
        gains = metrics.string_stability_gains(spacing, list(range(spacing.shape[1])))
        finite = gains[np.isfinite(gains)]
        out["string_stability_max_gain"] = float(finite.max()) if finite.size else None
    else:
        out["string_stability_max_gain"] = None
    if traj.get("lateral_offset"):
        mean_d, max_d = metrics.lane_deviation(np.stack(traj["lateral_offset"]))
        out["lane_deviation_mean_m"], out["lane_deviation_max_m"] = mean_d, max_d
    else:
        out["lane_deviation_mean_m"] = out["lane_deviation_max_m"] = None
    out["intersection_delay_s"] = final.get("intersection_delay_s", final.get("intersection_delay"))
    for key, val in final.items():
        out.setdefault(f"final_{key}", val)
    return out


def run_episodes(env: VecEnv, policy: Policy, episodes: int, seed: int, max_steps: int = 100_000
                 ) -> list[dict[str, Any]]:
    """Run `policy` until `episodes` episodes have finished; one metrics dict per episode."""
    E = env.num_envs
    nxt = env.reset(seed=seed)
    ret = torch.zeros(E, dtype=torch.float64)
    coll = torch.zeros(E, dtype=torch.float64)
    steps = torch.zeros(E, dtype=torch.long)
    traj: list[dict[str, list[np.ndarray]]] = [{k: [] for k in TRAJECTORY_KEYS} for _ in range(E)]
    done_episodes: list[dict[str, Any]] = []
    for _ in range(max_steps):
        result = env.step(policy(nxt.obs))
        ret += result.team_reward.double()
        coll += result.info["collisions"].double()
        steps += 1
        for key in TRAJECTORY_KEYS:
            val = result.info.get(key)
            if torch.is_tensor(val) and val.dim() == 2:
                arr = val.detach().double().numpy()
                for e in range(E):
                    traj[e][key].append(arr[e])
        for e in torch.nonzero(result.done).flatten().tolist():
            final = {k[len("final_"):]: float(v[e]) for k, v in result.info.items()
                     if k.startswith("final_") and torch.is_tensor(v) and v.dim() == 1}
            done_episodes.append(_episode_summary(float(ret[e]), int(steps[e]), float(coll[e]), traj[e], final))
            ret[e], coll[e], steps[e] = 0.0, 0.0, 0
            traj[e] = {k: [] for k in TRAJECTORY_KEYS}
            if len(done_episodes) >= episodes:
                return done_episodes
        nxt = result
    raise RuntimeError(f"only {len(done_episodes)} of {episodes} episodes finished in {max_steps} steps")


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
        from marlcc.trainer.export import load_policy

        session, _ = load_policy(ns.onnx)
        scenario = ns.scenario or session.get_modelmeta().custom_metadata_map.get("marlcc.scenario", "testbed")
        no_belief, no_dgc, source = ns.no_belief, ns.no_dgc, str(ns.onnx)
    else:
        scenario, no_belief, no_dgc, source = ns.scenario or "testbed", ns.no_belief, ns.no_dgc, ns.controller
    args = ppo.Args(scenario=scenario, num_envs=ns.num_envs, num_steps=1, total_env_steps=ns.num_envs,
                    num_agents=ns.num_agents, seed=ns.seed, no_belief=no_belief, no_dgc=no_dgc)
    env = ppo.make_env(args)
    if ns.checkpoint is not None:
        policy = actor_policy(ppo.actor_from_checkpoint(ckpt), env.action_scale)
    elif ns.onnx is not None:
        policy = onnx_policy(str(ns.onnx), env.action_scale)
    else:
        policy = controller_policy(env, ns.controller)
    episodes = run_episodes(env, policy, ns.episodes, ns.seed)
    return {"policy": source, "scenario": scenario, "seed": ns.seed, "no_belief": no_belief, "no_dgc": no_dgc,
            "aggregate": aggregate(episodes), "episodes": episodes}


def format_report(report: dict[str, Any]) -> str:
    agg = report["aggregate"]
    lines = [f"{report['policy']} on {report['scenario']}: {agg['episodes']} episodes, "
             f"{agg['collision_free_episodes']} collision-free, {agg['collisions_total']:g} collisions in total"]
    for key in ("return", "collisions", "steps", "spacing_error_rms_m", "lane_deviation_mean_m",
                "lane_deviation_max_m", "string_stability_max_gain", "intersection_delay_s"):
        s = agg.get(key)
        if s and s["mean"] is not None:
            lines.append(f"  {key:<27} mean {s['mean']:10.4g}  median {s['median']:10.4g}  "
                         f"min {s['min']:10.4g}  max {s['max']:10.4g}")
        else:
            lines.append(f"  {key:<27} n/a")
    return "\n".join(lines)

