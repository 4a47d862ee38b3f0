"""Agent-steps per second of the fleet simulator (sensing, comms and beliefs on) against VMAS, same run.

    .venv/bin/python bench/sim_throughput.py [--json out.json] [--threads 1] [--steps 10] [--compile] \
        [--grid testbed:64x5,testbed:256x10,ring:256x20 ...] [--no-vmas] [--stages]

Ours: `FleetEnv` with N cars (5 ultrasonic beams x 3 rays against walls and the nearest cars at 10 Hz, IMU, a
5-state UKF per car, the lossy delayed broadcast, observations). On the ring, N other than 22 keeps the
circumference per car (230 m / 22). VMAS: the `navigation` scenario (holonomic agents with LIDAR) with the same
envs and agents, zero actions. Rows: impl, scenario, envs, agents, agent_steps_per_s (median over timing
blocks), ms_per_step. `--compile` adds a torch.compile'd row for every grid point; `--stages` the
milliseconds per step of each stage of `FleetEnv.step` (`trainer.sim.stages`) at every point, in the JSON
and printed.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

import marlcc.trainer  # noqa: F401
from marlcc.trainer.sim.env import FleetEnv, SimConfig
from marlcc.trainer.sim.stages import StageTimes

GRID = ("testbed:64x5", "testbed:64x10", "testbed:256x5", "testbed:256x10", "testbed:1024x5", "testbed:1024x10",
        "ring:64x20", "ring:256x20", "ring:64x100")
TARGET = ("testbed", 256, 10)
VMAS_MAX_AGENTS = 20
"""VMAS navigation cannot place more agents in its world without overlap (it retries its spawn without end)."""
RING_M_PER_CAR = 230.0 / 22


def parse_point(text: str) -> tuple[str, int, int]:
    """'testbed:256x10' -> ('testbed', 256, 10)."""
    try:
        scenario, size = text.split(":")
        envs, agents = (int(v) for v in size.split("x"))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"grid point {text!r}: want SCENARIO:ENVSxAGENTS (testbed:256x10)") from err
    return scenario, envs, agents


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


def make_env(scenario: str, envs: int, agents: int, compiled: bool) -> FleetEnv:
    kwargs = {"circumference_m": RING_M_PER_CAR * agents} if scenario == "ring" else {}
    return FleetEnv(scenario, SimConfig(num_envs=envs, seed=0, terminate_on_collision=False, compile=compiled),
                    num_agents=agents, **kwargs)


def ours(scenario: str, envs: int, agents: int, steps: int, compiled: bool, stages: bool) -> tuple[float, dict]:
    """(median seconds per step, ms per step of each stage or {})."""
    env = make_env(scenario, envs, agents, compiled)
    actions = env.default_actions()
    sec = _time(lambda: env.step(actions), steps)
    if not stages:
        return sec, {}
    env.stage_times = StageTimes()
    for _ in range(steps):
        env.step(actions)
    return sec, env.stage_times.per_step_ms(steps)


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
    parser.add_argument("--compile", action="store_true", help="also time torch.compile'd steps at every point")
    parser.add_argument("--grid", nargs="+", type=parse_point, default=[parse_point(p) for p in GRID],
                        help="points SCENARIO:ENVSxAGENTS (default: %(default)s)")
    parser.add_argument("--no-vmas", action="store_true", help="skip VMAS")
    parser.add_argument("--stages", action="store_true", help="per-stage milliseconds of each of our rows")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = []

    def add(impl: str, scenario: str, envs: int, agents: int, sec: float, stages: dict) -> None:
        row = {"impl": impl, "scenario": scenario, "envs": envs, "agents": agents,
               "agent_steps_per_s": envs * agents / sec, "ms_per_step": 1e3 * sec, "threads": args.threads}
        if stages:
            row["stage_ms"] = stages
        rows.append(row)
        print(f"{impl:<18} {scenario:<8} {envs:>5} {agents:>6} {envs * agents / sec:>14,.0f} {1e3 * sec:>9.1f}",
              flush=True)
        for name, ms in stages.items():
            print(f"    {name:<16} {ms:8.2f} ms")

    print(f"{'impl':<18} {'scenario':<8} {'envs':>5} {'agents':>6} {'agent-steps/s':>14} {'ms/step':>9}")
    for scenario, envs, agents in args.grid:
        for compiled in (False, True) if args.compile else (False,):
            torch._dynamo.reset()  # a fresh compile per point (static shapes; the recompile limit is 8)
            sec, stages = ours(scenario, envs, agents, args.steps, compiled, args.stages)
            add("marlcc-compiled" if compiled else "marlcc", scenario, envs, agents, sec, stages)
        if not args.no_vmas and agents <= VMAS_MAX_AGENTS:
            add("vmas-navigation", "-", envs, agents, vmas_navigation(envs, agents, args.steps), {})
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows, "target": {"scenario": TARGET[0], "envs": TARGET[1], "agents": TARGET[2],
                                                "agent_steps_per_s": 200_000}}, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
