"""Sim-to-HIL transfer: the same policy scored in the trainer's simulator and on the emulated fleet.

    .venv/bin/python bench/sim_vs_hil.py --hil-report out/fleet_policy.json --hil-trace out/fleet-run/trace.npz \
        [--onnx models/testbed.onnx] [--episodes 8] [--sim-json out/eval.json] [--json out/sim_vs_hil.json]

The simulator side is `marlcc-train evaluate --onnx MODEL --scenario testbed --env human_fraction=0`
(all five cars autonomous, as in the HIL fleet), unless `--sim-json` gives a saved evaluate JSON. The
HIL side is a `marlcc-hil fleet --controller policy` report and its trace.npz. Both sides use the
shared metric functions (shared/metrics.py). The HIL "return" is the simulator's own team reward
(trainer.sim.rewards.step_rewards) evaluated on the HIL ground truth resampled at the simulator's step,
summed over one episode horizon (40 s): reward retention = HIL return / sim return.
Run the fleet with the scenario's cruise speed (`--target-speed 0.9`) for a like-for-like comparison.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from marlcc.shared.track import testbed
from marlcc.trainer.sim.core import build_context
from marlcc.trainer.sim.env import FleetEnv
from marlcc.trainer.sim.rewards import step_rewards


def sim_report(onnx: Path, episodes: int, seed: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "eval.json"
        cmd = [str(Path(sys.executable).parent / "marlcc-train"), "evaluate", "--onnx", str(onnx), "--scenario",
               "testbed", "--episodes", str(episodes), "--num-envs", str(episodes), "--seed", str(seed),
               "--env", "human_fraction=0", "--json", str(out)]
        subprocess.run(cmd, check=True)
        return json.loads(out.read_text())


def hil_return(trace_path: Path) -> tuple[float, int]:
    """(team return over one sim horizon, steps used) of the HIL truth under the simulator's reward."""
    env = FleetEnv("testbed", human_fraction=0.0)
    sc = env.scenario
    z = np.load(trace_path)
    t, x = z["t"], z["x"]
    track = testbed()
    grid = np.arange(t[0], t[-1], sc.dt_s)[: sc.horizon_steps + 1]
    idx = np.clip(np.searchsorted(t, grid), 0, len(t) - 1)
    n = x.shape[1]
    s, d, e = track.to_track(x[idx, :, 0].ravel(), x[idx, :, 1].ravel(), x[idx, :, 2].ravel())
    zz = np.stack([s.reshape(-1, n), d.reshape(-1, n), e.reshape(-1, n), x[idx, :, 3], x[idx, :, 4]], axis=-1)
    zt = torch.tensor(zz, dtype=torch.float32)[:, None]  # [T, E=1, N, 5]
    route = torch.zeros(1, n, dtype=torch.long)
    accel = torch.zeros(1, n)
    total = 0.0
    for k in range(zt.shape[0] - 1):
        ctx = build_context(zt[k], route, env.routes, env.table, env.config.k_near, env.zone_m)
        reward, ev = step_rewards(zt[k], zt[k + 1], accel, route, ctx, env.routes, env.consts, env.weights)
        accel = ev["accel"]
        total += float(reward.mean())
    return total, zt.shape[0] - 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hil-report", type=Path, required=True)
    ap.add_argument("--hil-trace", type=Path, required=True)
    ap.add_argument("--onnx", type=Path, default=Path("models/testbed.onnx"))
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--sim-json", type=Path, help="a saved `marlcc-train evaluate --json` instead of running it")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    sim = json.loads(args.sim_json.read_text()) if args.sim_json else sim_report(args.onnx, args.episodes, args.seed)
    agg = sim["aggregate"]
    hil = json.loads(args.hil_report.read_text())
    ret, steps = hil_return(args.hil_trace)

    def mean(key: str) -> float | None:
        return (agg.get(key) or {}).get("mean")

    lane = hil.get("lane", {})
    rows = [
        ("return (one 40 s horizon)", mean("return"), ret),
        ("return per step", mean("return") / mean("steps") if mean("return") is not None and mean("steps") else None,
         ret / steps),
        ("collisions", mean("collisions"), float(hil["safety"]["collisions"])),
        ("spacing error RMS (m)", mean("spacing_error_rms_m"), hil.get("platoon", {}).get("spacing_error_rms_m")),
        ("min gap (m)", mean("min_gap_m"), hil["safety"].get("min_gap_m")),
        ("lane deviation mean (cm)", 100 * mean("lane_deviation_mean_m") if mean("lane_deviation_mean_m") is not None
         else None, lane.get("deviation_mean_cm")),
        ("lane deviation max (cm)", 100 * mean("lane_deviation_max_m") if mean("lane_deviation_max_m") is not None
         else None, lane.get("deviation_max_cm")),
        ("string stability max gain", mean("string_stability_max_gain"),
         hil.get("platoon", {}).get("string_stability", {}).get("max_gain")),
        ("crossing conflicts", mean("crossing_conflicts"), hil["safety"].get("crossing_conflicts")),
        ("mean speed (m/s)", mean("mean_speed_mps"), hil.get("speed_mps", {}).get("mean")),
    ]
    table = []
    print(f"{'metric':<28} {'sim':>10} {'HIL':>10} {'HIL/sim':>8}")
    for name, a, b in rows:
        ratio = b / a if a not in (None, 0) and b is not None else None
        table.append({"metric": name, "sim": a, "hil": b, "ratio": ratio})
        fa = f"{a:10.4g}" if a is not None else f"{'-':>10}"
        fb = f"{b:10.4g}" if b is not None else f"{'-':>10}"
        fr = f"{ratio:8.3f}" if ratio is not None else f"{'-':>8}"
        print(f"{name:<28} {fa} {fb} {fr}")
    print(f"(HIL return from {steps} steps of the trace; sim over {agg.get('episodes')} episodes)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": table, "hil_steps": steps, "sim_episodes": agg.get("episodes")},
                                        indent=2) + "\n")


if __name__ == "__main__":
    main()
