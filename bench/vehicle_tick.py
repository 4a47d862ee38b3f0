"""Benchmark of the car runtime: per-stage tick compute time, RSS, start-up to first command, CPU per car.

N real `marlcc-vehicle` processes drive loopback cars (pty devices played by a world in a separate
process, loopback Zenoh between the cars) for a few seconds. Figures:
- per-stage compute time of every tick (drivers, ukf, publish, fusion, policy, linearization, guard,
  actuate, record), median and p99, from the `stages_s` the runtime logs each tick ("record" is the
  previous tick's), and their sum (tick compute, wall time: the target is p99 <= 2 ms), and the tick's
  CPU time (thread_time: the same work without the time the OS gave to other processes);
- RSS of each car process near the end of the run (target <= 150 MB);
- start-up to first command: process launch -> first Maestro command on its pty (target <= 2 s);
- CPU per car: user + system time over the run's wall time (share of one core);
- loop lag and missed deadlines from the rate keeper.

    .venv/bin/python bench/vehicle_tick.py [--cars 3] [--seconds 8] [--controller policy|cacc] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from marlcc.vehicle.config import write_config
from marlcc.vehicle.recorder import read_log
from marlcc.vehicle.runtime import STAGES

BASE_PORT = 27600


def world_main(starts: list[float], to_parent, stop) -> None:
    """Child process: the loopback world; reports configs, then first-command times, then stops."""
    from marlcc.vehicle.hil_sim.loopback import LoopbackWorld

    world = LoopbackWorld(starts, seed=0).start()
    to_parent.send([world.config(c).to_dict() for c in world.cars])
    first: dict[int, float | None] = {c.car_id: None for c in world.cars}
    while not stop.is_set():
        for c in world.cars:
            if first[c.car_id] is None and c.commands:
                first[c.car_id] = time.monotonic()
        time.sleep(0.002)
    to_parent.send(first)
    world.close()


def tiny_policy(path: Path) -> str:
    """A hand-made linear-tanh actor (onnx helper API; no torch) with the export metadata: cruise control and
    lane keeping written as weights on the observation, so the benchmark cars drive the way real ones would."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from marlcc.shared import policy_meta
    from marlcc.shared.observation import LAYOUT

    W = np.zeros((LAYOUT.size, 2), np.float32)
    W[LAYOUT.index("target_speed"), 0], W[LAYOUT.index("own_speed"), 0] = 1.0, -1.0  # s'' ~ v_target - v
    W[LAYOUT.index("own_lateral_offset"), 1] = -0.8  # d'' ~ -8 d (offset scaled by 0.3, action by 3)
    W[LAYOUT.index("own_heading_error"), 1] = -0.67  # d'' ~ -5 d', d' ~ v e_psi
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "W"], ["h"]), helper.make_node("Tanh", ["h"], ["action"])], "bench_actor",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", LAYOUT.size])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", 2])],
        initializer=[numpy_helper.from_array(W, "W")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    for k, v in policy_meta.make_metadata("bench", "hand-made", [1.0, 3.0], "bench").items():
        model.metadata_props.add(key=k, value=v)
    onnx.save(model, str(path))
    return str(path)


def proc_usage(pid: int) -> tuple[float, float]:
    """(RSS MB, user+system CPU seconds) of a process."""
    rss_kb = next(int(line.split()[1]) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                  if line.startswith("VmRSS:"))
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return rss_kb / 1024.0, (int(fields[11]) + int(fields[12])) / ticks


def stats_ms(values: list[float]) -> dict[str, float]:
    a = 1e3 * np.asarray(values)
    return {"median_ms": round(float(np.median(a)), 4), "p99_ms": round(float(np.percentile(a, 99)), 4),
            "max_ms": round(float(a.max()), 4)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cars", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--controller", choices=["policy", "cacc"], default="policy")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="vehicle_tick_"))
    ctx = mp.get_context("fork")
    parent_end, child_end = ctx.Pipe()
    stop = ctx.Event()
    starts = [0.5 + 1.6 * i for i in range(args.cars)]
    world = ctx.Process(target=world_main, args=(starts, child_end, stop), daemon=True)
    world.start()
    configs = parent_end.recv()
    model = tiny_policy(tmp / "policy.onnx") if args.controller == "policy" else ""
    ports = [f"tcp/127.0.0.1:{BASE_PORT + i}" for i in range(args.cars)]
    procs, launched, logs = [], [], []
    for i, cfg in enumerate(configs):
        cfg["zenoh"] = {"listen": [ports[i]], "connect": ports[:i], "multicast": False}
        cfg["policy"] = {"controller": args.controller, "path": model}
        path = write_config(cfg, tmp / f"car{i + 1}.toml")
        logs.append(tmp / f"car{i + 1}.mcap")
        launched.append(time.monotonic())
        procs.append(subprocess.Popen([sys.executable, "-m", "marlcc.vehicle.cli", "--config", str(path),
                                       "--log", str(logs[-1]), "--duration", str(args.seconds)],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
    time.sleep(max(0.5, args.seconds - 0.5))
    usage = [proc_usage(p.pid) for p in procs]
    wall = [time.monotonic() - t for t in launched]
    errors = [p.communicate(timeout=30)[1] for p in procs]
    stop.set()
    first = parent_end.recv()
    world.join(timeout=5)

    per_stage: dict[str, list[float]] = {s: [] for s in STAGES}
    totals, cpu, lags, missed, states = [], [], [], [], {}
    for log in logs:
        ticks = [r for topic, r in read_log(log) if topic == "/tick"][5:]  # skip start-up ticks
        for r in ticks:
            for s in STAGES:
                per_stage[s].append(r["stages_s"].get(s, 0.0))
            totals.append(sum(r["stages_s"].values()))
            cpu.append(r["cpu_s"])
            lags.append(r["lag_s"])
            states[r["command"]["state"]] = states.get(r["command"]["state"], 0) + 1
        missed.append(ticks[-1]["missed_deadlines"] if ticks else None)
    cars = []
    for i, p in enumerate(procs):
        first_s = first.get(i + 1)
        cars.append({"car_id": i + 1, "returncode": p.returncode, "rss_mb": round(usage[i][0], 1),
                     "missed_deadlines": missed[i],
                     "cpu_share_of_one_core": round(usage[i][1] / wall[i], 3),
                     "first_command_s": round(first_s - launched[i], 3) if first_s else None})
    result = {
        "cars": args.cars, "seconds": args.seconds, "controller": args.controller, "ticks": len(totals),
        "stages": {s: stats_ms(v) for s, v in per_stage.items() if v},
        "tick_compute": stats_ms(totals) if totals else None,
        "tick_cpu": stats_ms(cpu) if cpu else None,
        "loop_lag": stats_ms(lags) if lags else None,
        "guard_states": states,
        "per_car": cars,
        "targets": {"tick_compute_p99_ms": 2.0, "rss_mb": 150.0, "first_command_s": 2.0},
    }
    print(f"vehicle tick benchmark: {args.cars} cars x {args.seconds:.0f} s, controller {args.controller}, "
          f"{len(totals)} ticks")
    print(f"{'stage':<16}{'median ms':>12}{'p99 ms':>10}{'max ms':>10}")
    for name, st in [*result["stages"].items(), ("tick compute", result["tick_compute"]),
                     ("tick CPU time", result["tick_cpu"]),
                     ("loop lag", result["loop_lag"])]:
        if st:
            print(f"{name:<16}{st['median_ms']:>12.3f}{st['p99_ms']:>10.3f}{st['max_ms']:>10.3f}")
    print(f"{'car':<5}{'rc':>4}{'RSS MB':>9}{'CPU/core':>10}{'first cmd s':>13}{'missed':>8}")
    for c in cars:
        print(f"{c['car_id']:<5}{c['returncode']:>4}{c['rss_mb']:>9.1f}{c['cpu_share_of_one_core']:>10.3f}"
              f"{c['first_command_s'] if c['first_command_s'] is not None else float('nan'):>13.3f}"
              f"{c['missed_deadlines']!s:>8}")
    print("guard states:", states)
    for e in errors:
        if "Traceback" in e:
            print(e[-2000:], file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0 if all(c["returncode"] == 0 for c in cars) else 1


if __name__ == "__main__":
    sys.exit(main())
