"""Robustness of a trained policy to radio delay and packet loss at evaluation (the paper's claim: stable to
80 ms delay and 20 % loss), against CACC on the same episodes.

    .venv/bin/python bench/robustness.py [--onnx models/ring.onnx] [--delays 0.02 0.05 0.1] \
        [--losses 0 0.1 0.3] [--episodes 8] [--seed 1000] [--controllers policy cacc] [--json out.json]

Each cell evaluates with `CommConfig(delay_mean_s=d, loss=p)` (delay std 10 ms, truncated to d +- 30 ms, at
least 5 ms) on --episodes episodes at --seed (the same episodes for every cell and controller). The policy was
trained at the default radio: 50 ms mean delay, 5 % loss. Rows: controller, delay, loss, mean return,
collision-free episodes, collisions. The policy's scenario is the model's.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from marlcc.trainer import evaluate
from marlcc.trainer.algos import ppo
from marlcc.trainer.sim.controllers import controller_policy


def radio(delay_s: float, loss: float) -> dict[str, float]:
    """CommConfig overrides for a mean delay and a loss (std 10 ms, truncated to +- 30 ms, at least 5 ms)."""
    return {"delay_mean_s": delay_s, "delay_std_s": 0.01, "delay_min_s": max(0.005, delay_s - 0.03),
            "delay_max_s": delay_s + 0.03, "loss": loss}


def cell(controller: str, onnx: str, scenario: str, delay_s: float, loss: float, episodes: int, seed: int) -> dict:
    args = ppo.Args(scenario=scenario, num_envs=episodes, num_steps=1, total_env_steps=episodes, seed=seed,
                    comm=radio(delay_s, loss))
    env = ppo.make_env(args)
    policy = (evaluate.onnx_policy(onnx, env.action_scale) if controller == "policy"
              else controller_policy(env, controller))
    t0 = time.perf_counter()
    agg = evaluate.aggregate(evaluate.run_episodes(env, policy, episodes, seed))
    return {"controller": controller, "delay_s": delay_s, "loss": loss, "episodes": episodes, "seed": seed,
            "return_mean": agg["return"]["mean"], "return_min": agg["return"]["min"],
            "collision_free_episodes": agg["collision_free_episodes"], "collisions_total": agg["collisions_total"],
            "wall_s": round(time.perf_counter() - t0, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--onnx", default="models/ring.onnx")
    p.add_argument("--delays", type=float, nargs="+", default=[0.02, 0.05, 0.1], help="mean delays, s")
    p.add_argument("--losses", type=float, nargs="+", default=[0.0, 0.1, 0.3], help="loss probabilities")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--controllers", nargs="+", default=["policy", "cacc"], choices=["policy", "cacc", "idm"])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    from marlcc.shared import policy_meta
    from marlcc.trainer.export import load_policy

    session, _ = load_policy(a.onnx)
    scenario = session.get_modelmeta().custom_metadata_map.get(policy_meta.SCENARIO, "testbed")
    rows = []
    print(f"{'controller':<10} {'delay ms':>8} {'loss':>5} {'return':>8} {'min':>8} {'collision-free':>14}"
          f"  ({scenario})")
    for controller in a.controllers:
        for d in a.delays:
            for loss in a.losses:
                r = cell(controller, a.onnx, scenario, d, loss, a.episodes, a.seed)
                rows.append(r)
                print(f"{controller:<10} {1e3 * d:>8.0f} {loss:>5.2f} {r['return_mean']:>8.1f} {r['return_min']:>8.1f} "
                      f"{r['collision_free_episodes']:>8d} / {a.episodes:<3d}", flush=True)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"onnx": a.onnx, "scenario": scenario, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
