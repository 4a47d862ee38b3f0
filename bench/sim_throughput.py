"""Agent-steps per second of the fleet simulator (sensing, comms and beliefs on) against VMAS, same run.

    .venv/bin/python bench/sim_throughput.py [--json out.json] [--threads 1] [--steps 10] [--compile]

Ours: `FleetEnv` on the testbed map with N cars (5 ultrasonic beams x 3 rays against walls and the
nearest cars at 10 Hz, IMU, a 5-state UKF per car, the lossy delayed broadcast, observations).
VMAS: the `navigation` scenario (holonomic agents with LIDAR) with the same envs and agents, zero
actions. Rows: impl, envs, agents, agent_steps_per_s (median over timing blocks), ms_per_step.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

import marlcc.trainer  # noqa: F401
from marlcc.trainer.sim.env import FleetEnv, SimConfig

GRID = ((64, 5), (64, 10), (256, 5), (256, 10))
TARGET = (256, 10)


def _time(step, steps: int, warmup: int = 3, blocks: int = 3) -> float:
    """Median seconds per step over `blocks` blocks of `steps` steps after `warmup` steps."""
    for _ in range(warmup):
        step()
    per = []
    for _ in range(blocks):
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        per.append((time.perf_counter() - t0) / steps)
    return statistics.median(per)


def ours(envs: int, agents: int, steps: int, compiled: bool) -> float:
    env = FleetEnv("testbed", SimConfig(num_envs=envs, seed=0, terminate_on_collision=False, compile=compiled),
                   num_agents=agents)
    actions = env.default_actions()
    return _time(lambda: env.step(actions), steps)


def vmas_navigation(envs: int, agents: int, steps: int) -> float:
    import vmas

    env = vmas.make_env("navigation", num_envs=envs, device="cpu", continuous_actions=True, n_agents=agents,
                        seed=0)
    actions = [torch.zeros(envs, 2) for _ in range(agents)]
    return _time(lambda: env.step(actions), steps)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the rows here")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1 is fastest when busy)")
    parser.add_argument("--steps", type=int, default=10, help="steps per timing block")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile'd ray casts at E=256, N=10")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = []
    for envs, agents in GRID:
        for impl, fn in (("marlcc", lambda e, n: ours(e, n, args.steps, False)),
                         ("vmas-navigation", lambda e, n: vmas_navigation(e, n, args.steps))):
            sec = fn(envs, agents)
            rows.append({"impl": impl, "envs": envs, "agents": agents, "agent_steps_per_s": envs * agents / sec,
                         "ms_per_step": 1e3 * sec, "threads": args.threads})
    if args.compile:
        sec = ours(*TARGET, args.steps, True)
        rows.append({"impl": "marlcc-compiled", "envs": TARGET[0], "agents": TARGET[1],
                     "agent_steps_per_s": TARGET[0] * TARGET[1] / sec, "ms_per_step": 1e3 * sec,
                     "threads": args.threads})
    print(f"{'impl':<18} {'envs':>5} {'agents':>6} {'agent-steps/s':>14} {'ms/step':>9}")
    for r in rows:
        rate, ms = r["agent_steps_per_s"], r["ms_per_step"]
        print(f"{r['impl']:<18} {r['envs']:>5} {r['agents']:>6} {rate:>14,.0f} {ms:>9.1f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows, "target": {"envs": TARGET[0], "agents": TARGET[1],
                                                "agent_steps_per_s": 200_000}}, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
