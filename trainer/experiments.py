"""`marlcc-train experiment NAME`: the paper's experiments, one definition each, over seeds.

    marlcc-train experiment --list
    marlcc-train experiment convergence --budget 300000 --seeds 1 2 3 --out results/convergence
    marlcc-train experiment robustness --onnx models/ring.onnx --seeds 1000 --hil
    marlcc-train experiment credit --backend ray --workers 8

An experiment names its scenarios, its methods (a `marlcc-train train` algorithm with flags, or a classical
controller that is evaluated only), a metric set and, where it has one, a grid (agents N, or the radio's delay
and loss at evaluation). Each (scenario, method, seed, N) is a job: train the method with `marlcc-train train`
into `<runs-root>/<budget>/<run>/` (a finished run is reused, an unfinished one resumed: a sweep can stop and
go on), with a validation evaluation every `--eval-every` iterations (seed 500; the best collision-free
checkpoint is kept), then evaluate the validation-selected actor (`--policy best`) on held-out episodes at seed
10000 + seed (cached in the run folder while the checkpoint is unchanged). CACC and IDM are evaluated on the same
episodes. Jobs run one after the other in this process (`--workers 1`), in local processes, or on Ray
(`--backend ray`: `ray.init()` joins the cluster `RAY_ADDRESS` names, else starts one on this machine).

Each experiment writes to `--out` (default `results/NAME`): `runs.csv` (one row per job and grid cell),
`table.md` (mean and 95 % Student-t confidence half-width over seeds, per scenario / method / cell) and PNGs
(training curves with bands; the robustness grid; return per agent against N; the string-stability gain).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import pathlib
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

VALIDATION_SEED = 500
HELDOUT_SEED_OFFSET = 10_000
RING_M_PER_CAR = 230.0 / 22
"""Each ring car keeps the 22-car ring's road when N changes (Sugiyama's density)."""


# -- definitions ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Method:
    """A row of an experiment: a learner (`algorithm` with `marlcc-train train` flags) or a controller."""

    label: str
    algorithm: str | None = None
    flags: tuple[str, ...] = ()
    scenario_flags: tuple[tuple[str, tuple[str, ...]], ...] = ()
    """flags for one scenario only, e.g. (("ring", ("--upstream-credit", "4")),)"""
    controller: str | None = None
    """cacc, idm or barrier: evaluated on the same episodes, not trained"""

    @property
    def trained(self) -> bool:
        return self.algorithm is not None

    def train_flags(self, scenario: str) -> tuple[str, ...]:
        return self.flags + dict(self.scenario_flags).get(scenario, ())


@dataclass(frozen=True)
class Experiment:
    name: str
    claim: str
    """what the paper claims (its numbers), what this experiment measures"""
    scenarios: tuple[str, ...]
    methods: tuple[Method, ...]
    budget: int
    """default frames per training run (2-core budgets; the paper's are larger: see results/README.md)"""
    metrics: tuple[str, ...]
    agents: tuple[int | None, ...] = (None,)
    """agents per env (None: the scenario's default); scalability sweeps it"""
    radio: tuple[tuple[float, float], ...] = ()
    """(mean delay s, loss) cells at evaluation (robustness); empty: the training radio"""
    max_agents: tuple[tuple[str, int], ...] = ()
    """scenarios that hold at most this many agents: larger N are skipped there"""


MARLCC = Method("marlcc", "marlcc", scenario_flags=(("ring", ("--upstream-credit", "4")),))
MAPPO = Method("mappo", "mappo")
IPPO = Method("ippo", "ippo")
MADDPG = Method("maddpg", "maddpg")
CACC = Method("cacc", controller="cacc")
BARRIER = Method("barrier", controller="barrier")
"""full along-track demand through the learners' safety layer (`ppo.barrier_policy`): what a learner that always
pushed would drive"""
COMMON_FLAGS = {"ring": ("--safety-headway-s", "0.4")}
"""Settings of every learner on a scenario (the shipped ring policy's); every scenario also trains the
longitudinal control only (`--no-learn-lateral`, the lane-keeping assist steers), as the shipped models do."""

BASE_METRICS = ("return", "collisions_per_episode", "collision_free", "spacing_error_rms_m", "control_error")
GRID_DELAYS = (0.02, 0.05, 0.08, 0.1)
GRID_LOSSES = (0.0, 0.05, 0.2, 0.3)

EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in (
    Experiment(
        "convergence",
        "MARL-CC converges in ~3e4 steps against MADDPG's ~7e4 and reaches 95 % of its final return at 4.8k "
        "episodes against MADDPG's 10.2k; it beats MAPPO and the classical controllers",
        ("ring", "testbed", "intersection", "merge"), (MARLCC, MAPPO, IPPO, MADDPG, CACC, BARRIER), 300_000,
        (*BASE_METRICS, "frames_to_95", "episodes_to_95", "train_wall_s")),
    Experiment(
        "credit",
        "Shapley credit gains +22 % return over a shared team reward",
        ("testbed",),
        (Method("shapley exact", "marlcc", ("--shapley-method", "exact", "--q-form", "mlp")),
         Method("shapley mc K=8", "marlcc", ("--shapley-method", "mc", "--shapley-samples", "8", "--q-form", "mlp")),
         Method("shapley factorised M=3", "marlcc",
                ("--shapley-method", "factorised", "--shapley-neighbourhood", "3", "--q-form", "mlp")),
         Method("shapley additive", "marlcc"),
         Method("shapley upstream k=2", "marlcc", ("--upstream-credit", "2")),
         Method("team reward", "mappo"), Method("local reward", "ippo"), CACC, BARRIER),
        300_000, (*BASE_METRICS, "frames_to_95")),
    Experiment(
        "ablations",
        "each of belief conditioning, the feedback-linearized action space and Shapley credit matters; "
        "control error 3.2 % for MARL-CC against 5.1-6.5 % without",
        ("ring",),
        (MARLCC, Method("marlcc --no-belief", "marlcc", ("--no-belief",), MARLCC.scenario_flags),
         Method("marlcc --no-dgc", "marlcc", ("--no-dgc",), MARLCC.scenario_flags),
         Method("marlcc --no-shapley", "marlcc", ("--no-shapley",)), CACC, BARRIER),
        300_000, BASE_METRICS),
    Experiment(
        "robustness",
        "stable to 80 ms delay and 20 % packet loss (trained at 50 ms / 5 %)",
        ("ring",), (MARLCC, CACC, BARRIER), 300_000, BASE_METRICS,
        radio=tuple((d, p) for d in GRID_DELAYS for p in GRID_LOSSES)),
    Experiment(
        "scalability",
        "the return per agent drops only 4.8 % from N = 20 to N = 100 (factorised credit)",
        ("ring", "intersection"), (MARLCC, CACC, BARRIER), 300_000, (*BASE_METRICS, "return_per_agent", "frames_per_s"),
        agents=(10, 20, 50, 100), max_agents=(("intersection", 20),)),
    Experiment(
        "string-stability",
        "the learned platoon damps the leader's dip along the string (spacing-error gain <= 1)",
        ("ring",), (MARLCC, MAPPO, CACC, BARRIER), 300_000,
        (*BASE_METRICS, "string_stability_max_gain", "string_stability_median_gain")),
)}


# -- jobs -----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Settings:
    """What every job of one `marlcc-train experiment` call shares."""

    budget: int
    runs_root: pathlib.Path
    envs: int = 64
    steps: int = 64
    eval_every: int = 3
    val_episodes: int = 4
    eval_episodes: int = 8
    policy: str = "best"
    threads: int = 1
    compile_sim: bool = False
    train_args: tuple[str, ...] = ()
    env: tuple[tuple[str, str, Any], ...] = ()
    """(scenario, keyword, value): scenario keywords of training and evaluation (`--env ring:human_fraction=0`)"""
    onnx: str | None = None
    """evaluate this exported policy as the learner row instead of training (robustness, string stability)"""


@dataclass(frozen=True)
class Job:
    experiment: str
    scenario: str
    method: Method
    seed: int
    agents: int | None
    radio: tuple[tuple[float, float], ...]
    settings: Settings


def jobs_of(exp: Experiment, settings: Settings, seeds: Sequence[int], scenarios: Sequence[str] | None = None,
            methods: Sequence[str] | None = None, agents: Sequence[int] | None = None) -> list[Job]:
    """Every (scenario, method, N, seed) of `exp`, the selections applied (unknown names raise)."""
    scenarios = tuple(scenarios or exp.scenarios)
    labels = [m.label for m in exp.methods]
    for name in methods or ():
        if name not in labels:
            raise ValueError(f"experiment {exp.name}: no method {name!r}; its methods are {labels}")
    chosen = [m for m in exp.methods if not methods or m.label in methods]
    cap = dict(exp.max_agents)
    out = []
    for scenario in scenarios:
        for n in (agents or exp.agents):
            if n is not None and n > cap.get(scenario, n):
                continue
            for method in chosen:
                for seed in seeds:
                    out.append(Job(exp.name, scenario, method, seed, n, exp.radio, settings))
    return out


def scenario_env(job: Job) -> dict[str, Any]:
    """The scenario keywords of a job: `--env` ones, and at N agents the ring keeps its density."""
    out = {"circumference_m": RING_M_PER_CAR * job.agents} if job.scenario == "ring" and job.agents else {}
    return {**out, **{k: v for scenario, k, v in job.settings.env if scenario == job.scenario}}


def parse_env(items: Sequence[str]) -> tuple[tuple[str, str, Any], ...]:
    """`SCENARIO:KEY=JSON` items -> (scenario, key, value) triples."""
    out = []
    for item in items:
        scenario, _, assignment = item.partition(":")
        key, sep, value = assignment.partition("=")
        if not (scenario and sep and key):
            raise SystemExit(f"marlcc-train experiment: --env expects SCENARIO:KEY=JSON, got {item!r}")
        try:
            out.append((scenario, key, json.loads(value)))
        except json.JSONDecodeError:
            out.append((scenario, key, value))
    return tuple(out)


def run_dir_of(job: Job) -> pathlib.Path:
    parts = [job.scenario, job.method.label.replace(" ", "_").replace("=", "").replace("--", "")]
    if job.agents:
        parts.append(f"n{job.agents}")
    return job.settings.runs_root / str(job.settings.budget) / "_".join([*parts, f"s{job.seed}"])


def train_argv(job: Job, run_dir: pathlib.Path, resume: bool) -> list[str]:
    """The `marlcc-train train` command line of a job."""
    s, m = job.settings, job.method
    argv = ["train", "--scenario", job.scenario, "--algorithm", str(m.algorithm), "--seed", str(job.seed),
            "--budget", str(s.budget), "--num-envs", str(s.envs), "--num-steps", str(s.steps),
            "--run-dir", str(run_dir), "--torch-threads", str(s.threads), "--no-tensorboard", "--quiet",
            "--eval-every", str(s.eval_every), "--eval-episodes", str(s.val_episodes),
            "--eval-seed", str(VALIDATION_SEED), "--no-learn-lateral", *COMMON_FLAGS.get(job.scenario, ())]
    if job.agents:
        argv += ["--num-agents", str(job.agents)]
    argv += [x for k, v in scenario_env(job).items() for x in ("--env", f"{k}={json.dumps(v)}")]
    argv += ["--compile-sim"] if s.compile_sim else []
    argv += [*m.train_flags(job.scenario), *s.train_args]
    return argv + (["--resume"] if resume else [])


def train(job: Job) -> pathlib.Path:
    """Train a job's run (reused when finished, resumed when not); its folder."""
    import torch

    from marlcc.trainer import cli

    run_dir = run_dir_of(job)
    ckpt = run_dir / "checkpoint.pt"
    if ckpt.exists():
        state = torch.load(ckpt, weights_only=False)
        from marlcc.trainer.algos import ppo

        if state["iteration"] >= ppo.Args(**state["args"]).num_iterations:
            diff = cli.settings_diff(cli.train_settings(train_argv(job, run_dir, resume=True)), state["args"])
            if diff:
                raise RuntimeError(f"{run_dir} finished with other training settings {diff} (run, this sweep): "
                                   "give this sweep its own --runs-root")
            return run_dir
    code = cli.main(train_argv(job, run_dir, resume=ckpt.exists()))
    if code == cli.INTERRUPTED_EXIT:
        raise KeyboardInterrupt(f"{run_dir} interrupted; the same command resumes it")
    if code:
        raise RuntimeError(f"marlcc-train {' '.join(train_argv(job, run_dir, ckpt.exists()))} exited {code}")
    return run_dir


def radio(delay_s: float, loss: float) -> dict[str, float]:
    """CommConfig overrides for a mean delay and a loss (std 10 ms, truncated to +- 30 ms, at least 5 ms)."""
    return {"delay_mean_s": delay_s, "delay_std_s": 0.01, "delay_min_s": max(0.005, delay_s - 0.03),
            "delay_max_s": delay_s + 0.03, "loss": loss}


def evaluation_env(job: Job, seed: int, episodes: int, comm: dict[str, float] | None = None):
    from marlcc.trainer.algos import ppo

    flags = job.method.train_flags(job.scenario)
    args = ppo.Args(scenario=job.scenario, num_envs=episodes, num_steps=1, total_env_steps=episodes, seed=seed,
                    num_agents=job.agents, env_kwargs=scenario_env(job), comm=comm or {},
                    no_belief="--no-belief" in flags, no_dgc="--no-dgc" in flags)
    return ppo.make_env(args)


def learned_policy(job: Job, run_dir: pathlib.Path | None, env) -> Callable:
    import torch

    from marlcc.trainer import evaluate
    from marlcc.trainer.algos import ppo

    if run_dir is None:
        return evaluate.onnx_policy(str(job.settings.onnx), env.action_scale)
    name = "checkpoint_best.pt" if job.settings.policy == "best" else "checkpoint.pt"
    path = run_dir / name if (run_dir / name).exists() else run_dir / "checkpoint.pt"
    return evaluate.actor_policy(ppo.actor_from_checkpoint(torch.load(path, weights_only=False)), env.action_scale)


def flag_value(flags: Sequence[str], name: str) -> str | None:
    """The value of `--name V` or `--name=V` in a flag list (the last one given), else None."""
    value = None
    for i, flag in enumerate(flags):
        if flag == name and i + 1 < len(flags):
            value = flags[i + 1]
        elif flag.startswith(name + "="):
            value = flag.partition("=")[2]
    return value


def baseline_policy(job: Job, env) -> Callable:
    """A controller row: CACC or IDM, or the barrier baseline behind the safety layer the job's learners train
    with (the scenario's flags and `--train-arg`s: `--safety-headway-s` and the margin and speed-cap factors)."""
    from marlcc.trainer.algos import ppo
    from marlcc.trainer.sim.controllers import controller_policy

    if job.method.controller != "barrier":
        return controller_policy(env, str(job.method.controller))
    flags = (*COMMON_FLAGS.get(job.scenario, ()), *job.settings.train_args)
    safety = {name: float(v) for name in ("safety_headway_s", "safety_margin_factor", "safety_max_speed_factor")
              if (v := flag_value(flags, "--" + name.replace("_", "-"))) is not None}
    return ppo.barrier_policy(ppo.Args(scenario=job.scenario, **safety), env)


def run_job(job: Job) -> list[dict[str, Any]]:
    """Train (if the method learns and no --onnx is given), evaluate held out; one row per radio cell."""
    import torch

    from marlcc.trainer import evaluate

    s, m = job.settings, job.method
    torch.set_num_threads(s.threads)
    run_dir = train(job) if m.trained and s.onnx is None else None
    seed = HELDOUT_SEED_OFFSET + job.seed
    base = {"experiment": job.experiment, "scenario": job.scenario, "method": m.label, "seed": job.seed,
            "agents": job.agents, "budget": s.budget if run_dir else None,
            "policy": (s.onnx if m.trained and run_dir is None else str(run_dir or m.controller))}
    if run_dir is not None:
        base.update(training_figures(run_dir / "progress.csv"))
    rows = []
    for delay, loss in job.radio or ((None, None),):
        comm = radio(delay, loss) if delay is not None else None
        cache = (run_dir / f"heldout_{s.policy}_{seed}_{s.eval_episodes}_{delay}_{loss}.json") if run_dir else None
        ckpt = run_dir / "checkpoint.pt" if run_dir else None
        if cache is not None and cache.exists() and cache.stat().st_mtime >= ckpt.stat().st_mtime:
            agg = json.loads(cache.read_text())
        else:
            env = evaluation_env(job, seed, s.eval_episodes, comm)
            policy = learned_policy(job, run_dir, env) if m.trained else baseline_policy(job, env)
            t0 = time.monotonic()
            agg = evaluate.aggregate(evaluate.run_episodes(env, policy, s.eval_episodes, seed))
            if cache is not None:
                cache.write_text(json.dumps(agg))
            if delay is not None:  # a grid: say each cell, they take minutes
                print(f"  {job.scenario} {m.label} seed {job.seed}: {1e3 * delay:.0f} ms, loss {loss:g}: return "
                      f"{agg['return']['mean']:.1f}, {agg['collision_free_episodes']}/{agg['episodes']} collision-free "
                      f"({time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True)
        rows.append({**base, "delay_s": delay, "loss": loss, **heldout_figures(agg)})
    return rows


def heldout_figures(agg: dict[str, Any]) -> dict[str, float | None]:
    """A row's figures from a held-out aggregate. The return is the team's, and the team reward is already the mean
    of the cars' rewards (`trainer.sim.rewards`), so it is the return per agent too: the one figure that compares
    fleets of different N (until 2026-12-22 `return_per_agent` divided it by N once more)."""
    def mean(key: str) -> float | None:
        return (agg.get(key) or {}).get("mean")

    ret = mean("return")
    return {"return": ret, "collisions_per_episode": mean("collisions"),
            "collision_free": agg["collision_free_episodes"] / max(1, agg["episodes"]),
            "spacing_error_rms_m": mean("spacing_error_rms_m"), "control_error": mean("control_error"),
            "string_stability_max_gain": mean("string_stability_max_gain"),
            "string_stability_median_gain": (agg.get("string_stability_max_gain") or {}).get("median"),
            "min_gap_m": mean("min_gap_m"),
            "mean_speed_mps": mean("mean_speed_mps"),
            "return_per_agent": ret, "episodes": agg["episodes"]}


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


def training_figures(csv_path: pathlib.Path) -> dict[str, float | None]:
    rows = list(csv.DictReader(csv_path.open())) if csv_path.exists() else []
    reached = to_95(csv_path) if rows else {"frames": None, "episodes": None}
    rates = [float(r["frames_per_s"]) for r in rows if r.get("frames_per_s") not in (None, "")]
    return {"frames": float(rows[-1]["global_step"]) if rows else None,
            "frames_to_95": reached["frames"], "episodes_to_95": reached["episodes"],
            "train_wall_s": float(rows[-1]["wall_s"]) if rows and rows[-1].get("wall_s") else None,
            "frames_per_s": statistics.median(rates) if rates else None}


# -- running them ---------------------------------------------------------------------------------------
def run_jobs(jobs: Sequence[Job], backend: str = "local", workers: int = 1,
             progress: Callable[[int, int, Job, float], None] | None = None) -> list[dict[str, Any]]:
    """Run every job (in order of the list's results); `progress(done, total, job, seconds)` after each."""
    t0 = time.monotonic()
    results: dict[int, list[dict[str, Any]]] = {}

    def note(i: int, rows: list[dict[str, Any]]) -> None:
        results[i] = rows
        if progress is not None:
            progress(len(results), len(jobs), jobs[i], time.monotonic() - t0)

    if backend == "ray":
        try:
            import ray
        except ImportError:
            raise SystemExit("marlcc-train experiment --backend ray needs the ray package: "
                             "pip install -e '.[train,cluster]'") from None
        ray.init(ignore_reinit_error=True, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(num_cpus=jobs[0].settings.threads if jobs else 1)(run_job)
        pending = {remote.remote(job): i for i, job in enumerate(jobs)}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            note(pending.pop(ready[0]), ray.get(ready[0]))
    elif backend == "local" and workers > 1:
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from multiprocessing import get_context

        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(run_job, job): i for i, job in enumerate(jobs)}
            for fut in as_completed(futures):
                note(futures[fut], fut.result())
    elif backend == "local":
        for i, job in enumerate(jobs):
            note(i, run_job(job))
    else:
        raise ValueError(f"backend {backend!r}: choose local or ray")
    return [row for i in range(len(jobs)) for row in results[i]]


# -- tables and plots -----------------------------------------------------------------------------------
def ci95(values: Iterable[float | None]) -> tuple[float | None, float | None, int]:
    """(mean, 95 % Student-t half-width, n) of the finite values (half-width None below two)."""
    from marlcc.trainer.plots import T_95

    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not vals:
        return None, None, 0
    if len(vals) == 1:
        return vals[0], None, 1
    return statistics.fmean(vals), T_95.get(len(vals) - 1, 1.96) * statistics.stdev(vals) / math.sqrt(len(vals)), \
        len(vals)


GROUP_KEYS = ("scenario", "agents", "delay_s", "loss", "method")


def summarize(rows: Sequence[dict[str, Any]], metrics: Sequence[str]) -> list[dict[str, Any]]:
    """One row per (scenario, N, radio cell, method): each metric's (mean, half-width, n) over seeds."""
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[tuple(r.get(k) for k in GROUP_KEYS)].append(r)
    return [{**dict(zip(GROUP_KEYS, key, strict=True)), "seeds": sorted({r["seed"] for r in members}),
             **{m: ci95(r.get(m) for r in members) for m in metrics}} for key, members in groups.items()]


def fmt_cell(stat: tuple[float | None, float | None, int]) -> str:
    mean, half, _ = stat
    if mean is None:
        return "n/a"
    digits = 0 if abs(mean) >= 1000 else 3 if abs(mean) < 1 else 1
    return f"{mean:.{digits}f}" + ("" if half is None else f" ± {half:.{digits}f}")


def markdown_table(summary: Sequence[dict[str, Any]], metrics: Sequence[str]) -> str:
    keys = [k for k in GROUP_KEYS if any(r.get(k) is not None for r in summary)]
    head = [*keys, "seeds", *metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in summary:
        cells = [str(r[k]) for k in keys] + [str(len(r["seeds"]))] + [fmt_cell(r[m]) for m in metrics]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_outputs(exp: Experiment, rows: list[dict[str, Any]], out: pathlib.Path, meta: dict[str, Any]
                  ) -> list[pathlib.Path]:
    """runs.csv, table.md, summary.json and the experiment's PNGs; the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "runs.csv", out / "table.md", out / "summary.json"]
    fields = list(dict.fromkeys(k for r in rows for k in r))
    with written[0].open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    summary = summarize(rows, exp.metrics)
    settings = ", ".join(f"{k} {v}" for k, v in meta.items() if k not in ("command",))
    written[1].write_text(f"# {exp.name}\n\nClaim: {exp.claim}.\n\n`{meta.get('command', '')}`\n\n{settings}\n\n"
                          "Each cell: mean ± the 95 % Student-t half-width over seeds (no ± with one seed). "
                          f"Held-out episodes at seed {HELDOUT_SEED_OFFSET} + seed.\n\n"
                          + markdown_table(summary, exp.metrics) + "\n")
    written[2].write_text(json.dumps({"experiment": exp.name, "claim": exp.claim, **meta, "summary": summary},
                                     indent=2, default=str))
    written += plot_experiment(exp, rows, summary, out)
    return written


def plot_experiment(exp: Experiment, rows: Sequence[dict[str, Any]], summary: Sequence[dict[str, Any]],
                    out: pathlib.Path) -> list[pathlib.Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from marlcc.trainer import plots

    written = []
    curves = {pathlib.Path(r["policy"]) / "progress.csv": f"{r['scenario']} {r['method']}" +
              (f" N={r['agents']}" if r.get("agents") else "") for r in rows if r.get("budget")}
    curves = {p: label for p, label in curves.items() if p.exists()}
    if curves:
        refs: dict[str, dict[str, float]] = defaultdict(dict)
        for r in summary:
            if r["method"] in ("cacc", "barrier") and r["return"][0] is not None and not r.get("agents") \
                    and r.get("delay_s") is None:
                refs[r["scenario"]][f"{r['method']} (held out)"] = r["return"][0]
        path = out / "curves.png"
        plots.plot_curves(list(curves), path, metric="eval_return", references=refs, labels=curves,
                          title=f"{exp.name}: validation return")
        written.append(path)
    if exp.radio:
        path = out / "grid.png"
        methods = sorted({r["method"] for r in summary})
        losses = sorted({r["loss"] for r in summary})
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        for k, method in enumerate(methods):
            for j, loss in enumerate(losses):
                pts = sorted((r["delay_s"], r["return"][0], r["collision_free"][0]) for r in summary
                             if r["method"] == method and r["loss"] == loss and r["return"][0] is not None)
                if not pts:
                    continue
                d, ret, free = zip(*pts, strict=True)
                style = dict(color=f"C{j}", linestyle=("-", "--", ":", "-.")[k % 4], marker="o")
                axes[0].plot(1e3 * np.array(d), ret, label=f"{method}, loss {loss:g}", **style)
                axes[1].plot(1e3 * np.array(d), free, **style)
        axes[0].set_ylabel("held-out return")
        axes[1].set_ylabel("collision-free share of episodes")
        for ax in axes:
            ax.set_xlabel("mean radio delay at evaluation, ms")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7)
        fig.suptitle(f"{exp.name}: {exp.claim}", fontsize=9)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    if len(exp.agents) > 1:
        path = out / "scaling.png"
        fig, ax = plt.subplots(figsize=(6, 4))
        for k, key in enumerate(sorted({(r["scenario"], r["method"]) for r in summary})):
            pts = sorted((r["agents"], *r["return_per_agent"][:2]) for r in summary
                         if (r["scenario"], r["method"]) == key and r["return_per_agent"][0] is not None)
            if pts:
                n, mean, half = zip(*pts, strict=True)
                ax.errorbar(n, mean, yerr=[h or 0.0 for h in half], marker="o", capsize=3, color=f"C{k}",
                            label=" ".join(key))
        ax.set_xscale("log")
        ax.set_xlabel("agents N")
        ax.set_ylabel("held-out return per agent")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    if "string_stability_median_gain" in exp.metrics:
        path = out / "string_stability.png"
        stats = [(f"{r['scenario']} {r['method']}", *r["string_stability_median_gain"][:2]) for r in summary
                 if r["string_stability_median_gain"][0] is not None]
        if stats:
            fig, ax = plt.subplots(figsize=(6, 4))
            names, mean, half = zip(*stats, strict=True)
            ax.bar(names, mean, yerr=[h or 0.0 for h in half], capsize=4, color="C0")
            ax.axhline(1.0, color="black", linestyle="--", linewidth=1, label="gain 1 (string stable below)")
            ax.set_yscale("log")
            ax.set_ylabel("largest spacing-error gain along the platoon\n(median over episodes, mean over seeds)")
            ax.legend(fontsize=8)
            fig.tight_layout()
            fig.savefig(path, dpi=120)
            plt.close(fig)
            written.append(path)
    return written


# -- the HIL points of the robustness experiment ----------------------------------------------------------
HIL_POINTS = ((0.05, 0.05), (0.08, 0.2), (0.1, 0.3))
"""(extra receive delay s, loss) on the emulated fleet: the training radio, the paper's claim, the worst cell"""


@dataclass(frozen=True)
class HilRun:
    delay_s: float
    loss: float
    seed: int
    duration_s: float = 30.0
    controller: str = "policy"


def hil_command(run: HilRun, run_dir: pathlib.Path, hil: str | None = None) -> list[str]:
    """`marlcc-hil fleet` with the link delay and loss injected into every car's receive path."""
    hil = hil or str(pathlib.Path(sys.executable).parent / "marlcc-hil")
    return [hil, "fleet", "--duration", str(run.duration_s), "--controller", run.controller, "--seed",
            str(run.seed), "--no-live", "--no-record", "--run-dir", str(run_dir / "run"), "--report",
            str(run_dir / "report.json"), "--fault", f"all.link=delayed:{run.delay_s}",
            "--fault", f"all.link=loss:{run.loss}"]


def run_hil(run: HilRun, out: pathlib.Path) -> dict[str, Any]:
    """One emulated fleet run; its row from the launcher's JSON report (exit code, contacts, gaps)."""
    run_dir = out / f"hil_d{int(1e3 * run.delay_s)}_l{int(100 * run.loss)}_s{run.seed}"
    run_dir.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(hil_command(run, run_dir), capture_output=True, text=True, timeout=run.duration_s + 300)
    (run_dir / "launcher.log").write_text(proc.stdout + proc.stderr)
    row: dict[str, Any] = {**dataclasses.asdict(run), "exit_code": proc.returncode}
    report = run_dir / "report.json"
    if report.exists():
        r = json.loads(report.read_text())
        row.update(collisions=r["safety"]["collisions"], min_gap_m=r["safety"]["min_gap_m"],
                   driven_s=r["run"]["driven_s"], distance_m=sum(c["distance_m"] for c in r["cars"].values()),
                   belief_error_rms_m=r["belief"]["position_error_rms_m"])
    return row


def hil_table(rows: Sequence[dict[str, Any]]) -> str:
    lines = ["| delay ms | loss | seed | exit | collisions | min gap m | fleet distance m |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        dist = r.get("distance_m")
        gap = r.get("min_gap_m")
        lines.append(f"| {1e3 * r['delay_s']:.0f} | {r['loss']:g} | {r['seed']} | {r['exit_code']} | "
                     f"{r.get('collisions', 'n/a')} | {'n/a' if gap is None else f'{gap:.3f}'} | "
                     f"{'n/a' if dist is None else f'{dist:.1f}'} |")
    return "\n".join(lines)


# -- the command ------------------------------------------------------------------------------------------
def add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", nargs="?", choices=sorted(EXPERIMENTS), help="the experiment (--list describes them)")
    p.add_argument("--list", action="store_true", help="list the experiments, their claims, methods and grids")
    p.add_argument("--budget", type=lambda s: int(float(s)), help="frames per training run (default: the "
                   "experiment's, sized for 2 cores; results/README.md lists the paper-size commands)")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--scenarios", nargs="+", help="a subset of the experiment's scenarios")
    p.add_argument("--methods", nargs="+", help="a subset of its methods, by label (quote labels with spaces)")
    p.add_argument("--agents", type=int, nargs="+", help="a subset of its agent counts (scalability)")
    p.add_argument("--out", type=pathlib.Path, help="output folder (default results/NAME)")
    p.add_argument("--runs-root", type=pathlib.Path, default=pathlib.Path("runs/experiments"),
                   help="training runs go to RUNS_ROOT/BUDGET/<scenario>_<method>[_n<N>]_s<seed>; experiments "
                        "that share a run (convergence, robustness, string stability) train it once")
    p.add_argument("--envs", type=int, default=64, help="parallel environments per training run")
    p.add_argument("--steps", type=int, default=64, help="vector steps per rollout")
    p.add_argument("--eval-every", type=int, default=3, help="iterations between validation evaluations")
    p.add_argument("--val-episodes", type=int, default=4, help="episodes per validation evaluation (seed 500)")
    p.add_argument("--eval-episodes", type=int, default=8, help="held-out episodes per job and cell")
    p.add_argument("--policy", choices=("best", "final"), default="best",
                   help="the validation-selected checkpoint, or the run's last")
    p.add_argument("--threads", type=int, default=1, help="torch threads per job")
    p.add_argument("--compile-sim", action="store_true", help="train with the compiled simulator")
    p.add_argument("--env", action="append", default=[], metavar="SCENARIO:KEY=JSON",
                   help="a scenario keyword for training and evaluation (repeatable), "
                        "e.g. --env testbed:human_fraction=0")
    p.add_argument("--train-arg", action="append", default=[], metavar="FLAG",
                   help="one more `marlcc-train train` flag for every run (repeatable), e.g. --train-arg=--gamma=0.998")
    p.add_argument("--onnx", help="evaluate this exported policy as the learner instead of training one "
                   "(robustness, string stability, scalability: the model trained at one N, run at every N; the "
                   "model's scenario must be the experiment's)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: in this process (--workers 1) or in local processes; ray: Ray tasks")
    p.add_argument("--workers", type=int, default=1, help="local processes running jobs at once")
    points = ", ".join(f"{1e3 * d:.0f} ms/{loss:g}" for d, loss in HIL_POINTS)
    p.add_argument("--hil", action="store_true", help="robustness: also run the emulated five-car fleet (the shipped "
                   f"testbed policy) at the delay/loss points {points}")
    p.add_argument("--hil-seconds", type=float, default=30.0, help="seconds of driving per HIL run")
    p.add_argument("--dry-run", action="store_true", help="print the jobs and their train commands, run nothing")


def describe() -> str:
    lines = []
    for e in EXPERIMENTS.values():
        lines.append(f"{e.name}: {e.claim}")
        lines.append(f"  scenarios {', '.join(e.scenarios)}; budget {e.budget:,} frames per run; methods: "
                     + "; ".join(m.label for m in e.methods))
        if e.radio:
            lines.append(f"  radio at evaluation: delays {sorted({d for d, _ in e.radio})} s x losses "
                         f"{sorted({p for _, p in e.radio})}")
        if len(e.agents) > 1:
            lines.append(f"  agents N: {list(e.agents)}" + "".join(f" ({s}: at most {n})" for s, n in e.max_agents))
        lines.append(f"  metrics: {', '.join(e.metrics)}")
    return "\n".join(lines)


def main(ns: argparse.Namespace, out_stream=None) -> int:
    out_stream = out_stream or sys.stderr  # the stream of the call (a redirected or captured one), not of the import
    if ns.list or ns.name is None:
        print(describe())
        return 0 if ns.list else 2
    exp = EXPERIMENTS[ns.name]
    if ns.onnx and exp.name not in ONNX_EXPERIMENTS:
        raise SystemExit(f"marlcc-train experiment {exp.name}: --onnx replaces training only in "
                         f"{', '.join(ONNX_EXPERIMENTS)}")
    settings = Settings(budget=ns.budget or exp.budget, runs_root=ns.runs_root, envs=ns.envs, steps=ns.steps,
                        eval_every=ns.eval_every, val_episodes=ns.val_episodes, eval_episodes=ns.eval_episodes,
                        policy=ns.policy, threads=ns.threads, compile_sim=ns.compile_sim,
                        train_args=tuple(ns.train_arg), env=parse_env(ns.env), onnx=ns.onnx)
    try:
        jobs = jobs_of(exp, settings, ns.seeds, ns.scenarios, ns.methods, ns.agents)
    except ValueError as err:
        raise SystemExit(f"marlcc-train experiment: {err}") from None
    if ns.onnx:  # the model is the learner row: no training, the controllers beside it
        scenario = model_scenario(ns.onnx)
        jobs = [j for j in jobs if j.scenario == scenario and (not j.method.trained or j.method == MARLCC)]
        if not jobs:
            raise SystemExit(f"marlcc-train experiment: {ns.onnx} was trained on {scenario}, not on "
                             f"{', '.join(ns.scenarios or exp.scenarios)}")
    out = ns.out or pathlib.Path("results") / exp.name
    if ns.dry_run:
        for j in jobs:
            what = (f"marlcc-train {' '.join(train_argv(j, run_dir_of(j), False))}" if j.method.trained and not ns.onnx
                    else f"evaluate {ns.onnx if j.method.trained else j.method.controller}")
            print(f"{j.scenario} {j.method.label} N={j.agents} seed {j.seed}: {what}", file=out_stream)
        print(f"{len(jobs)} jobs; outputs in {out}", file=out_stream)
        return 0

    def progress(done: int, total: int, job: Job, seconds: float) -> None:
        print(f"[{done}/{total}] {job.scenario} {job.method.label}" + (f" N={job.agents}" if job.agents else "")
              + f" seed {job.seed} done, {seconds / 60:.1f} min", file=out_stream, flush=True)

    print(f"{exp.name}: {len(jobs)} jobs, {settings.budget:,} frames per training run, backend {ns.backend}",
          file=out_stream, flush=True)
    rows = run_jobs(jobs, ns.backend, ns.workers, progress)
    command = "marlcc-train experiment " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["experiment"] else exp.name
    meta = {"command": command, "budget_frames": settings.budget, "seeds": list(ns.seeds), "envs": settings.envs,
            "steps": settings.steps, "eval_episodes": settings.eval_episodes, "policy": settings.policy,
            "onnx": ns.onnx, "machine": machine()}
    written = write_outputs(exp, rows, out, meta)
    if ns.hil and exp.name == "robustness":
        hil_rows = [run_hil(HilRun(d, p, seed, ns.hil_seconds), out / "hil") for d, p in HIL_POINTS
                    for seed in ns.seeds]
        (out / "hil.md").write_text("# robustness on the emulated fleet (models/testbed.onnx, 5 cars)\n\n"
                                    + hil_table(hil_rows) + "\n")
        (out / "hil.json").write_text(json.dumps(hil_rows, indent=2))
        written += [out / "hil.md", out / "hil.json"]
        print(hil_table(hil_rows), file=out_stream)
    print((out / "table.md").read_text(), file=out_stream)
    print("wrote " + ", ".join(str(p) for p in written), file=out_stream)
    return 0


ONNX_EXPERIMENTS = ("robustness", "string-stability", "scalability")
"""The experiments whose learner row an exported model can be (`--onnx`): they evaluate under other conditions (a
radio, a platoon's dip, another fleet size) what trained under one."""


def model_scenario(onnx: str) -> str:
    from marlcc.shared import policy_meta
    from marlcc.trainer.export import load_policy

    session, _ = load_policy(onnx)
    return session.get_modelmeta().custom_metadata_map.get(policy_meta.SCENARIO, "testbed")


def machine() -> str:
    import os
    import platform

    return f"{platform.machine()} {os.cpu_count()} cores, {platform.python_version()}"


__all__ = ["EXPERIMENTS", "Experiment", "Method", "Settings", "Job", "jobs_of", "run_job", "run_jobs", "summarize",
           "ci95", "to_95", "markdown_table", "write_outputs"]
