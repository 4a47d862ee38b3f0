"""How much of a learned policy is the barrier baseline: the share of its along-track actions that equal full demand
through the safety layer it was trained behind.

    .venv/bin/python bench/vs_barrier.py [--onnx models/ring.onnx] [--agents 0 50] [--episodes 2] [--seed 10001] \
        [--json out/bench/vs_barrier.json]

The exported model carries its safety layer (the headway barrier, the speed cap, the crossing clearance), so
its output is what the car applies. At every step of `--episodes` held-out episodes driven by the model, the
same observation also goes through the barrier baseline (`evaluate.onnx_barrier_policy`: +1 through the same
layer, built from the model's training metadata). Per N (0: the scenario's own; on the ring N cars keep the 22-car
ring's density, as `marlcc-train experiment scalability` does): the model's return, the barrier's return on
the same episodes (its own run), and over the connected cars' steps (`learning_mask`; humans and the scripted
leader left out) the share at which the model's along-track action equals the barrier's (within 1e-3 of the
action range), the share below it, and the mean and 5th percentile of the difference (action units).

A share near 1 means the learned policy drives as the barrier does: its margin over CACC is the barrier's.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import torch

from marlcc.trainer import evaluate
from marlcc.trainer.algos import ppo
from marlcc.trainer.experiments import RING_M_PER_CAR

EQUAL_TOL = 1e-3
"""|learned - barrier| along-track action (in units of the action range) below which the two are equal."""


def model_args(onnx: str, agents: int, seed: int, episodes: int) -> ppo.Args:
    from marlcc.shared import policy_meta
    from marlcc.trainer.export import load_policy

    session, _ = load_policy(onnx)
    scenario = session.get_modelmeta().custom_metadata_map.get(policy_meta.SCENARIO, "ring")
    env_kwargs = {"circumference_m": RING_M_PER_CAR * agents} if scenario == "ring" and agents else {}
    return ppo.Args(scenario=scenario, num_envs=episodes, num_steps=1, total_env_steps=episodes,
                    num_agents=agents or None, seed=seed, env_kwargs=env_kwargs)


def compare(onnx: str, agents: int, episodes: int, seed: int) -> dict:
    args = model_args(onnx, agents, seed, episodes)
    env = ppo.make_env(args)
    learned, barrier = evaluate.onnx_policy(onnx, env.action_scale), evaluate.onnx_barrier_policy(onnx)
    diffs: list[torch.Tensor] = []

    def act(obs: torch.Tensor) -> torch.Tensor:
        a = learned(obs)
        d = (a[..., 0] - barrier(obs)[..., 0]) / env.action_scale[0]
        diffs.append(d[env.learning_mask].flatten())
        return a

    model_eps = evaluate.run_episodes(env, act, episodes, seed)
    barrier_eps = evaluate.run_episodes(ppo.make_env(args), barrier, episodes, seed)
    d = torch.cat(diffs)
    mean = lambda eps: sum(e["return"] for e in eps) / len(eps)  # noqa: E731
    return {"agents": agents or env.num_agents, "episodes": episodes, "seed": seed,
            "model_return": round(mean(model_eps), 1), "barrier_return": round(mean(barrier_eps), 1),
            "connected_steps": int(d.numel()), "equal": round(float((d.abs() < EQUAL_TOL).float().mean()), 3),
            "below": round(float((d < -EQUAL_TOL).float().mean()), 3),
            "above": round(float((d > EQUAL_TOL).float().mean()), 3),
            "mean_diff": round(float(d.mean()), 4), "p05_diff": round(float(d.quantile(0.05)), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--onnx", default="models/ring.onnx")
    ap.add_argument("--agents", type=int, nargs="+", default=[0], help="N per row (0: the scenario's own)")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--seed", type=int, default=10001)
    ap.add_argument("--json", type=pathlib.Path)
    a = ap.parse_args()
    rows = []
    print("| N | model return | barrier return | connected-car steps | equal to the barrier | below | above "
          "| mean diff | 5th pct diff |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for n in a.agents:
        r = compare(a.onnx, n, a.episodes, a.seed)
        rows.append(r)
        print(f"| {r['agents']} | {r['model_return']} | {r['barrier_return']} | {r['connected_steps']} | {r['equal']} "
              f"| {r['below']} | {r['above']} | {r['mean_diff']} | {r['p05_diff']} |", flush=True)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"onnx": a.onnx, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
