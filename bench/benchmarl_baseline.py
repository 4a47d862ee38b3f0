"""BenchMARL's MAPPO against ours on one scenario, at equal frames, through the project's commands.

    .venv/bin/python bench/benchmarl_baseline.py [--scenario testbed] [--budget 16384] [--envs 16] [--steps 64]
                                                 [--episodes 10] [--out runs/bench_benchmarl] [--json out.json]

Runs, each as a subprocess (the commands are printed and kept in the JSON):
1. `marlcc-train train --algorithm mappo` (ours) and `marlcc-train baseline --library benchmarl --algorithm mappo`
   with the same envs, steps per batch, epochs, minibatches, gamma, seed and frames, each at its library's
   learning rate (ours 3e-4, BenchMARL's 5e-5: at 3e-4 its PPO diverges here);
   frames/s = frames / wall time of the command's training (collection and updates, start-up excluded: the
   last row of each progress.csv), and the median of the per-iteration figures (robust on a busy machine);
2. `marlcc-train evaluate` on BenchMARL's exported policy, on our MAPPO checkpoint and on `--controller cacc`,
   same seed and episodes: team return and collisions (the figures the issue asks for).
Short budgets are smoke figures, not a learning comparison: say the budget with the numbers.
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import shutil
import subprocess
import sys

BIN = pathlib.Path(sys.executable).parent


def sh(cmd: list[str]) -> None:
    print("$ " + " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def last_row(path: pathlib.Path) -> dict[str, str]:
    with path.open() as fh:
        return list(csv.DictReader(fh))[-1]


def evaluate(what: list[str], a: argparse.Namespace, out: pathlib.Path) -> dict:
    cmd = [str(BIN / "marlcc-train"), "evaluate", *what, "--scenario", a.scenario, "--episodes", str(a.episodes),
           "--num-envs", str(a.episodes), "--seed", str(a.eval_seed), "--json", str(out)]
    sh(cmd)
    agg = json.loads(out.read_text())["aggregate"]
    return {"command": " ".join(cmd), "return_mean": agg["return"]["mean"], "return_median": agg["return"]["median"],
            "collision_free_episodes": agg["collision_free_episodes"], "episodes": agg["episodes"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="testbed")
    p.add_argument("--budget", type=int, default=16384, help="training frames of each side")
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--steps", type=int, default=64, help="vector steps per batch")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--minibatches", type=int, default=16)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads of each side (1: two threads on a busy 2-core machine ran 4-5x slower)")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes of each policy")
    p.add_argument("--eval-seed", type=int, default=1000)
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench_benchmarl"))
    p.add_argument("--json", type=pathlib.Path)
    a = p.parse_args()
    if a.out.exists():
        shutil.rmtree(a.out)
    common = ["--scenario", a.scenario, "--budget", str(a.budget), "--num-envs", str(a.envs), "--num-steps",
              str(a.steps), "--update-epochs", str(a.epochs), "--num-minibatches", str(a.minibatches), "--seed",
              str(a.seed), "--torch-threads", str(a.threads)]
    ours_dir, theirs_dir = a.out / "ours_mappo", a.out / "benchmarl_mappo"
    ours_cmd = [str(BIN / "marlcc-train"), "train", "--algorithm", "mappo", *common, "--run-dir", str(ours_dir),
                "--no-tensorboard", "--quiet"]
    theirs_cmd = [str(BIN / "marlcc-train"), "baseline", "--library", "benchmarl", "--algorithm", "mappo", *common,
                  "--eval-episodes", str(a.episodes), "--run-dir", str(theirs_dir)]
    sh(ours_cmd)
    sh(theirs_cmd)
    rows = {}
    for name, run_dir, cmd in (("ours_mappo", ours_dir, ours_cmd), ("benchmarl_mappo", theirs_dir, theirs_cmd)):
        last = last_row(run_dir / "progress.csv")
        frames, wall = int(last["global_step"]), float(last["wall_s"])
        with (run_dir / "progress.csv").open() as fh:
            per_iteration = sorted(float(r["frames_per_s"]) for r in csv.DictReader(fh))
        rows[name] = {"command": " ".join(cmd), "frames": frames, "train_wall_s": wall,
                      "frames_per_s": round(frames / wall, 1),
                      "median_iteration_frames_per_s": per_iteration[len(per_iteration) // 2]}
    rows["benchmarl_mappo"]["benchmarl_eval_return"] = json.loads((theirs_dir / "summary.json").read_text())[
        "benchmarl_eval_return"]
    evals = {"benchmarl_mappo": evaluate(["--onnx", str(theirs_dir / "policy.onnx")], a, a.out / "eval_benchmarl.json"),
             "ours_mappo": evaluate(["--checkpoint", str(ours_dir / "checkpoint.pt")], a, a.out / "eval_ours.json"),
             "cacc": evaluate(["--controller", "cacc"], a, a.out / "eval_cacc.json")}
    print(f"\n{a.scenario}, {a.budget} frames each, {a.envs} envs x {a.steps} steps, {a.epochs} epochs x "
          f"{a.minibatches} minibatches")
    print(f"{'policy':<17}{'frames/s':>10}{'median it.':>12}{'eval return':>13}{'collision-free':>16}")
    for name, ev in evals.items():
        row = rows.get(name, {})
        fps, median = row.get("frames_per_s", float("nan")), row.get("median_iteration_frames_per_s", float("nan"))
        ret = ev["return_mean"]  # None: no finite return (a policy that outputs NaN)
        print(f"{name:<17}{fps:>10.1f}{median:>12.1f}{'n/a' if ret is None else f'{ret:.2f}':>13}"
              f"{ev['collision_free_episodes']:>11}/{ev['episodes']}")
    report = {"scenario": a.scenario, "budget": a.budget, "envs": a.envs, "steps": a.steps, "training": rows,
              "evaluation": evals}
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
