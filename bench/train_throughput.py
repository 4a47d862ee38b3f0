"""Training throughput: environment frames per second with learning included (rollout + PPO update).

    .venv/bin/python bench/train_throughput.py [--scenario ring] [--agents 10] [--envs 64] [--compile-sim]
        [--json out.json]

For each algorithm, a learner is built, one warm-up iteration is run, then `--iterations` timed
iterations; frames/s = frames / wall time of those iterations. `credit %` is the share of the
training step spent on Shapley credit (coalition values + combination); the issue asks < 20 % at
N = 20. Reference: BenchMARL's MAPPO trained at 312 frames/s on a 10-agent VMAS scenario here.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import torch

from marlcc.trainer.algos import make_learner, ppo

BENCHMARL_MAPPO_FPS = 312.0


def measure(algorithm: str, a: argparse.Namespace) -> dict:
    args = ppo.Args(scenario=a.scenario, algorithm=algorithm, num_agents=a.agents, num_envs=a.envs,
                    num_steps=a.steps, total_env_steps=a.envs * a.steps * (a.iterations + 1), seed=0,
                    shapley_samples=a.samples, shapley_method=a.shapley_method, update_epochs=a.epochs,
                    compile_sim=a.compile_sim, maddpg_learning_starts=0)  # maddpg: its gradient steps timed too
    learner = make_learner(args)
    learner.iterate()  # warm-up
    t0 = time.perf_counter()
    credit = rollout = update = 0.0
    for _ in range(a.iterations):
        s = learner.iterate()
        credit += s.get("credit_s", 0.0)
        rollout += s["rollout_s"]
        update += s["update_s"]
    wall = time.perf_counter() - t0
    frames = a.envs * a.steps * a.iterations
    return {"algorithm": algorithm, "scenario": a.scenario, "agents": a.agents, "envs": a.envs, "steps": a.steps,
            "update_epochs": a.epochs, "shapley_method": a.shapley_method, "shapley_samples": a.samples,
            "compile_sim": a.compile_sim,
            "frames_per_s": round(frames / wall, 1), "agent_steps_per_s": round(frames * a.agents / wall, 1),
            "rollout_share": round(rollout / wall, 3), "update_share": round(update / wall, 3),
            "credit_share": round(credit / wall, 3), "vs_benchmarl": round(frames / wall / BENCHMARL_MAPPO_FPS, 2)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="ring")
    p.add_argument("--agents", type=int, default=10)
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=32, help="vector steps per rollout")
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--samples", type=int, default=100, help="Shapley K")
    p.add_argument("--shapley-method", default="auto")
    p.add_argument("--algorithms", nargs="+", default=["marlcc", "mappo"])
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--compile-sim", action="store_true", help="torch.compile the simulator's ray casts")
    p.add_argument("--json", type=pathlib.Path)
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    rows = [measure(alg, a) for alg in a.algorithms]
    print(f"{'algorithm':<10}{'frames/s':>10}{'agent-steps/s':>15}{'x BenchMARL':>13}{'rollout':>9}{'update':>8}"
          f"{'credit':>8}   ({a.scenario}, N={a.agents}, E={a.envs}, T={a.steps}, threads={torch.get_num_threads()})")
    for r in rows:
        print(f"{r['algorithm']:<10}{r['frames_per_s']:>10.0f}{r['agent_steps_per_s']:>15.0f}{r['vs_benchmarl']:>13.2f}"
              f"{100 * r['rollout_share']:>8.0f}%{100 * r['update_share']:>7.0f}%{100 * r['credit_share']:>7.0f}%")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"torch_threads": torch.get_num_threads(), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
