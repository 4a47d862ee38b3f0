"""Frames per second of the simulator through each outside-library path, interleaved so a busy machine slows all alike.

    .venv/bin/python bench/env_wrappers_throughput.py [--scenario testbed] [--envs 16] [--steps 50] [--rounds 5]
                                                      [--threads 1] [--json out.json]

Each round times `--steps` steps of: `FleetEnv.step` with E envs (the batched simulator itself), the batched
TorchRL env `FleetTorchEnv` with E envs (`rollout`, random actions), and the PettingZoo env (one env, the path
TorchRL's PettingZooWrapper and BenchMARL's PettingZoo task take). A frame is one step of one env (all cars).
Prints the median over rounds of each and the ratios to `FleetEnv`.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import time

import numpy as np
import torch

from marlcc.trainer.ecosystem.torchrl_env import FleetTorchEnv
from marlcc.trainer.sim.env import FleetEnv, SimConfig
from marlcc.trainer.sim.pettingzoo_env import FleetParallelEnv


def timed(fn, frames: int) -> float:
    t0 = time.perf_counter()
    fn()
    return frames / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="testbed")
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=pathlib.Path)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    fleet = FleetEnv(a.scenario, SimConfig(num_envs=a.envs, seed=0))
    zero = torch.zeros(a.envs, fleet.num_agents, fleet.action_dim)
    batched = FleetTorchEnv(a.scenario, num_envs=a.envs, seed=0)
    start = batched.reset()
    zoo = FleetParallelEnv(a.scenario, seed=0)
    zoo.reset()
    rng = np.random.default_rng(0)

    def zoo_steps() -> None:
        for _ in range(a.steps):
            if not zoo.agents:
                zoo.reset()
            zoo.step({ag: rng.uniform(-1, 1, 2).astype(np.float32) for ag in zoo.agents})

    paths = {"FleetEnv.step": (lambda: [fleet.step(zero) for _ in range(a.steps)], a.envs * a.steps),
             "FleetTorchEnv (TorchRL)": (lambda: batched.rollout(a.steps, break_when_any_done=False,
                                                                 auto_reset=False, tensordict=start), a.envs * a.steps),
             "FleetParallelEnv (PettingZoo)": (zoo_steps, a.steps)}
    for fn, frames in paths.values():  # warm-up
        timed(fn, frames)
    samples: dict[str, list[float]] = {k: [] for k in paths}
    for _ in range(a.rounds):
        for name, (fn, frames) in paths.items():
            samples[name].append(timed(fn, frames))
    base = statistics.median(samples["FleetEnv.step"])
    rows = {name: {"frames_per_s": round(statistics.median(v), 1), "vs_fleetenv": round(statistics.median(v) / base, 3)}
            for name, v in samples.items()}
    print(f"{a.scenario}, E = {a.envs}, {a.steps} steps x {a.rounds} rounds, {a.threads} thread(s): median frames/s")
    for name, row in rows.items():
        print(f"  {name:<31}{row['frames_per_s']:>9.1f}   x{row['vs_fleetenv']:.3f}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"scenario": a.scenario, "envs": a.envs, "steps": a.steps, "rounds": a.rounds,
                                      "threads": a.threads, "paths": rows}, indent=2))


if __name__ == "__main__":
    main()
