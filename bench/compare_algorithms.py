"""MARL-CC vs MAPPO vs IPPO vs the CACC baseline, several seeds at equal environment frames.

    .venv/bin/python bench/compare_algorithms.py --budget 600000 --seeds 1 2 3 --runs-root runs/compare \
        --json out/compare/table.json --png out/compare/curves.png

Each (scenario, algorithm, seed) is trained with `marlcc-train train` (its defaults, the scenario as it
ships unless `--env` says otherwise) into `<runs-root>/<name>/` (a finished run is reused, an unfinished
one resumed), with a deterministic evaluation every `--eval-every` iterations on validation episodes
(seed 500); the final actor (`--policy best`: the validation-selected one) is then evaluated on
`--eval-episodes` episodes at seed 10000 + seed, distinct from training and validation (kept in the run's
folder and reused while the checkpoint is unchanged). `--algo-arg ALGO=FLAG` gives one algorithm's runs a
flag more (the ring's MARL-CC: `--algo-arg=marlcc=--upstream-credit=4`). CACC is evaluated only, on the same episodes.
Columns: final evaluation return, frames and training episodes to 95 % of the run's improvement (the
first validation point reaching initial + 0.95 (best - initial)), collisions per episode, spacing-error
RMS; mean +- std over seeds. The PNG shows the validation return against frames (mean and 95 % band
over seeds) with CACC's validation return as a dashed line. The defaults are a smoke run (< 3 min);
the figures need a real budget.
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import statistics

import numpy as np
import torch

from marlcc.trainer import cli, evaluate, plots
from marlcc.trainer.algos import ppo


def to_95(csv_path: pathlib.Path, metric: str = "eval_return") -> dict[str, float | None]:
    """Frames and training episodes when `metric` first reaches initial + 0.95 (best - initial)."""
    rows = list(csv.DictReader(csv_path.open()))
    episodes = np.cumsum([int(r["episodes"] or 0) for r in rows])
    points = [(i, float(r[metric])) for i, r in enumerate(rows) if r.get(metric) not in (None, "", "nan")]
    if len(points) < 2:
        return {"frames": None, "episodes": None}
    values = np.array([v for _, v in points])
    target = values[0] + 0.95 * (values.max() - values[0])
    row = points[int(np.argmax(values >= target))][0]
    return {"frames": float(rows[row]["global_step"]), "episodes": float(episodes[row])}


DEFAULT_ENV: tuple[str, ...] = ()
"""The scenarios as they ship (testbed with 30 % IDM humans, ring with N = 22)."""
VALIDATION_SEED = 500


def scenario_kwargs(items: list[str], scenario: str) -> dict[str, object]:
    """`SCENARIO:KEY=JSON` items -> the keyword arguments of one scenario."""
    out: dict[str, object] = {}
    for item in items:
        name, _, assignment = item.partition(":")
        key, sep, value = assignment.partition("=")
        if not sep or not key:
            raise SystemExit(f"--env expects SCENARIO:KEY=VALUE, got {item!r}")
        if name == scenario:
            out[key] = json.loads(value)
    return out


def algo_args(items: list[str], algorithm: str) -> list[str]:
    """`ALGO=FLAG` items -> the extra `marlcc-train train` flags of one algorithm (`marlcc=--upstream-credit=4`)."""
    out = []
    for item in items:
        name, sep, flag = item.partition("=")
        if not sep or not flag.startswith("--"):
            raise SystemExit(f"--algo-arg expects ALGO=--FLAG[=VALUE], got {item!r}")
        if name == algorithm:
            out.append(flag)
    return out


def train_run(scenario: str, algorithm: str, seed: int, a: argparse.Namespace) -> pathlib.Path:
    kwargs = scenario_kwargs(a.env, scenario)
    args = ppo.Args(scenario=scenario, algorithm=algorithm, seed=seed, total_env_steps=a.budget,
                    num_envs=a.envs, num_steps=a.steps, env_kwargs=kwargs)
    run_dir = a.runs_root / args.run_name
    ckpt = run_dir / "checkpoint.pt"
    if ckpt.exists() and torch.load(ckpt, weights_only=False)["iteration"] >= args.num_iterations:
        return run_dir
    argv = ["train", "--scenario", scenario, "--algorithm", algorithm, "--seed", str(seed), "--budget",
            str(a.budget), "--num-envs", str(a.envs), "--num-steps", str(a.steps), "--run-dir", str(run_dir),
            "--torch-threads", str(a.threads), "--no-tensorboard", "--quiet", "--eval-every", str(a.eval_every),
            "--eval-episodes", str(a.val_episodes), "--eval-seed", str(VALIDATION_SEED)]
    argv += [x for k, v in kwargs.items() for x in ("--env", f"{k}={json.dumps(v)}")]
    argv += a.train_arg + algo_args(a.algo_arg, algorithm)
    cli.main(argv + (["--resume"] if ckpt.exists() else []))
    return run_dir


def evaluate_env(scenario: str, a: argparse.Namespace, seed: int, num_envs: int | None = None):
    envs = num_envs or a.eval_envs
    args = ppo.Args(scenario=scenario, num_envs=envs, num_steps=1, total_env_steps=envs, seed=seed,
                    env_kwargs=scenario_kwargs(a.env, scenario))
    return ppo.make_env(args)


def summary(values: list[float | None]) -> dict[str, float | None]:
    vals = [v for v in values if v is not None]
    if not vals:
        return {"mean": None, "std": None}
    return {"mean": statistics.fmean(vals), "std": statistics.stdev(vals) if len(vals) > 1 else 0.0}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", nargs="+", default=["testbed", "ring"])
    p.add_argument("--algorithms", nargs="+", default=["marlcc", "mappo", "ippo"])
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--budget", type=int, default=4096, help="environment frames per run")
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=64)
    p.add_argument("--eval-episodes", type=int, default=4)
    p.add_argument("--eval-envs", type=int, default=4)
    p.add_argument("--eval-every", type=int, default=10, help="iterations between validation evaluations")
    p.add_argument("--val-episodes", type=int, default=8, help="episodes of each validation evaluation")
    p.add_argument("--env", nargs="+", default=list(DEFAULT_ENV), metavar="SCENARIO:KEY=JSON",
                   help=f"scenario keywords (default: {' '.join(DEFAULT_ENV)})")
    p.add_argument("--threads", type=int, default=1, help="torch threads per training run")
    p.add_argument("--train-arg", action="append", default=[], metavar="FLAG",
                   help="one more `marlcc-train train` argument for every run, e.g. --train-arg=--no-learn-lateral "
                        "(the shipped policy's setting); repeat for more")
    p.add_argument("--algo-arg", action="append", default=[], metavar="ALGO=FLAG",
                   help="one more `marlcc-train train` argument for one algorithm's runs, e.g. "
                        "--algo-arg=marlcc=--upstream-credit=4 (the ring's MARL-CC); repeat for more")
    p.add_argument("--policy", choices=("final", "best"), default="final",
                   help="the checkpoint evaluated on the held-out episodes: the run's last actor, or the one its "
                        "validation return selected (checkpoint_best.pt, as the shipped models are chosen)")
    p.add_argument("--runs-root", type=pathlib.Path, default=pathlib.Path("runs/compare"))
    p.add_argument("--json", type=pathlib.Path)
    p.add_argument("--png", type=pathlib.Path)
    a = p.parse_args()
    rows, csvs = [], []
    keys = ("return", "frames_to_95", "episodes_to_95", "collisions_per_episode", "spacing_error_rms_m")
    references: dict[str, dict[str, float]] = {}
    for scenario in a.scenarios:
        for method in [*a.algorithms, "cacc"]:
            per_seed = []
            for seed in a.seeds:
                env = evaluate_env(scenario, a, 10_000 + seed)
                if method == "cacc":
                    policy, reached = evaluate.controller_policy(env, "cacc"), {"frames": None, "episodes": None}
                else:
                    run_dir = train_run(scenario, method, seed, a)
                    csvs.append(run_dir / "progress.csv")
                    name = "checkpoint_best.pt" if a.policy == "best" else "checkpoint.pt"
                    reached = to_95(run_dir / "progress.csv")
                    cached = run_dir / f"heldout_{a.policy}_{10_000 + seed}_{a.eval_episodes}x{a.eval_envs}.json"
                    if cached.exists() and cached.stat().st_mtime >= (run_dir / name).stat().st_mtime:
                        agg = json.loads(cached.read_text())  # this checkpoint, these episodes: evaluated before
                    else:
                        ckpt = torch.load(run_dir / name, weights_only=False)
                        policy = evaluate.actor_policy(ppo.actor_from_checkpoint(ckpt), env.action_scale)
                        agg = evaluate.aggregate(evaluate.run_episodes(env, policy, a.eval_episodes, 10_000 + seed))
                        cached.write_text(json.dumps(agg))
                if method == "cacc":
                    agg = evaluate.aggregate(evaluate.run_episodes(env, policy, a.eval_episodes, 10_000 + seed))
                per_seed.append({"seed": seed, "return": agg["return"]["mean"],
                                 "collisions_per_episode": agg["collisions"]["mean"],
                                 "spacing_error_rms_m": (agg.get("spacing_error_rms_m") or {}).get("mean"),
                                 "frames_to_95": reached["frames"], "episodes_to_95": reached["episodes"]})
            if method == "cacc":  # CACC on the validation episodes the curves are measured on
                val = evaluate_env(scenario, a, VALIDATION_SEED, a.val_episodes)
                val_eps = evaluate.run_episodes(val, evaluate.controller_policy(val, "cacc"), a.val_episodes,
                                                VALIDATION_SEED)
                references[scenario] = {"CACC": evaluate.aggregate(val_eps)["return"]["mean"]}
            rows.append({"scenario": scenario, "method": method, "seeds": per_seed,
                         **{k: summary([s[k] for s in per_seed]) for k in keys}})

    def fmt(s: dict[str, float | None], digits: int = 2) -> str:
        return "n/a" if s["mean"] is None else f"{s['mean']:.{digits}f} +- {s['std']:.{digits}f}"

    print(f"\n{a.budget:,} frames per run, seeds {a.seeds}, {a.eval_episodes} evaluation episodes per seed, "
          f"env {' '.join(a.env)}, train args {' '.join(a.train_arg)} {' '.join(a.algo_arg)}, {a.policy} policy")
    print(f"{'scenario':<9}{'method':<8}{'return':>22}{'frames to 95%':>24}{'episodes to 95%':>20}"
          f"{'collisions/ep':>18}{'spacing RMS m':>18}")
    for r in rows:
        print(f"{r['scenario']:<9}{r['method']:<8}{fmt(r['return']):>22}{fmt(r['frames_to_95'], 0):>24}"
              f"{fmt(r['episodes_to_95'], 0):>20}{fmt(r['collisions_per_episode']):>18}"
              f"{fmt(r['spacing_error_rms_m'], 3):>18}")
    if a.png:
        plots.plot_curves(csvs, a.png, metric="eval_return", references=references,
                          title=f"validation return, {a.budget:,} frames, {len(a.seeds)} seeds")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"budget": a.budget, "seeds": a.seeds, "env": a.env, "envs": a.envs,
                                      "train_args": a.train_arg, "algo_args": a.algo_arg, "policy": a.policy,
                                      "steps": a.steps, "eval_episodes": a.eval_episodes,
                                      "validation": {"seed": VALIDATION_SEED, "episodes": a.val_episodes,
                                                     "cacc": references}, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
