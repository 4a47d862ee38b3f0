"""`marlcc-train`: training, evaluation, plots and ONNX export.

    marlcc-train train --scenario testbed --algorithm marlcc --seed 1 --budget 2000000
    marlcc-train evaluate --checkpoint runs/testbed_marlcc_s1/checkpoint.pt --episodes 20
    marlcc-train evaluate --controller cacc --scenario testbed
    marlcc-train evaluate --sumo --onnx models/ring.onnx --episodes 5 --plot sumo_ring.png
    marlcc-train plot runs/*/progress.csv --out curves.png
    marlcc-train select --run-dir runs/testbed_marlcc_s1 --top 5 --episodes 16 --seed 500
    marlcc-train export --checkpoint runs/testbed_marlcc_s1/checkpoint.pt --out models/testbed.onnx
    marlcc-train experiment convergence --budget 300000 --seeds 1 2 3   (--list: all experiments)
    marlcc-train baseline --library benchmarl --algorithm mappo --scenario testbed --budget 200000

A run directory holds `args.json`, `progress.csv` (one row per iteration), TensorBoard events and
`checkpoint.pt` (written every `--checkpoint-every` iterations, at the end, and on Ctrl-C/SIGTERM);
`train --resume` continues from it (networks, optimizer, counters and random streams; the envs start
new episodes; a larger `--budget` extends the run).
"""

from __future__ import annotations

import argparse
import ast
import csv
import dataclasses
import inspect
import json
import math
import pathlib
import signal
import sys
import time
from typing import Any, TextIO

COMMANDS = {
    "train": "train an algorithm on a scenario (progress, CSV/TensorBoard logs, checkpoints, resumable)",
    "evaluate": "evaluate a checkpoint, an ONNX policy or a classical controller: return, collisions, spacing, ...",
    "plot": "training curves over seeds with confidence bands (PNG)",
    "export": "write the deterministic belief-conditioned actor to ONNX with layout metadata",
    "select": "re-validate a run's best kept checkpoints on more episodes of the validation seed; keep the best",
    "baseline": "train an outside library's algorithm (BenchMARL) on a scenario and export its policy",
    "experiment": "run one of the paper's experiments over seeds: CSV, Markdown table with 95 % CIs, PNGs",
    "plot-track": "draw a track (a built-in map or a track file): walls, centre line, crossings, starting grid",
}


# -- argument parsing: every ppo.Args field is an option, its docstring the help ---------------------
def _field_docs(cls: type) -> dict[str, str]:
    """The one-line docstrings under the fields of a dataclass (read from its source)."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(nxt, ast.Expr) \
                and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
            docs[node.target.id] = nxt.value.value
    return docs


def _add_args_options(parser: argparse.ArgumentParser) -> None:
    from marlcc.trainer.algos import ppo

    docs = _field_docs(ppo.Args)
    for f in dataclasses.fields(ppo.Args):
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        help_ = docs.get(f.name, "") + f" (default: {default})"
        if f.name == "env_kwargs":
            parser.add_argument("--env", dest="env_kwargs", action="append", default=[], metavar="KEY=JSON",
                                help="extra scenario keyword, e.g. --env packet_loss=0.1 (repeatable)")
        elif f.name == "reward_weights":
            parser.add_argument("--reward", dest="reward_weights", action="append", default=[], metavar="NAME=VALUE",
                                help="reward weight override, e.g. --reward collision=50 (repeatable; "
                                     "trainer.sim.rewards.RewardWeights)")
        elif f.name == "comm":
            parser.add_argument("--comm", dest="comm", action="append", default=[], metavar="NAME=VALUE",
                                help="radio override, e.g. --comm delay_mean_s=0.1 --comm loss=0.2 (repeatable; "
                                     "trainer.sim.comms.CommConfig)")
        elif isinstance(default, bool) and f.name.startswith("no_"):  # ablation switches: --no-shapley, ...
            parser.add_argument(flag, dest=f.name, action="store_true", default=default, help=help_)
        elif isinstance(default, bool):
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=default, help=help_)
        elif isinstance(default, tuple):  # e.g. --log-std-bounds -5 0, --q-hidden 256 256
            parser.add_argument(flag, dest=f.name, type=type(default[0]), nargs="+", default=default, help=help_)
        elif default is None:  # optional fields: their annotation names the type
            kind = {"target_kl": float, "num_agents": int, "pretrain_controller": str,
                    "init_log_std_lateral": float, "final_log_std": float}[f.name]
            parser.add_argument(flag, dest=f.name, type=kind, default=None, help=help_)
        else:
            kind = type(default)
            parser.add_argument(flag, dest=f.name, type=(lambda s: int(float(s))) if kind is int else kind,
                                default=default, help=help_)
    parser.add_argument("--budget", dest="total_env_steps", type=lambda s: int(float(s)),
                        help="alias of --total-env-steps (environment frames)")


def _parse_env_kwargs(items: list[str]) -> dict[str, Any]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"marlcc-train: --env expects KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="marlcc-train",
        description="Offline trainer of MARL-CC and its baselines on the vectorized fleet simulator.",
        epilog="commands:\n" + "\n".join(f"  {k:<9} {v}" for k, v in COMMANDS.items()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="command")

    train = sub.add_parser("train", help=COMMANDS["train"])
    _add_args_options(train)
    train.add_argument("--run-dir", type=pathlib.Path, help="output folder (default runs/<scenario>_<algo>_s<seed>)")
    train.add_argument("--runs-root", type=pathlib.Path, default=pathlib.Path("runs"), help="parent of run folders")
    train.add_argument("--resume", action="store_true", help="continue from <run-dir>/checkpoint.pt")
    train.add_argument("--init-from", type=pathlib.Path, metavar="CHECKPOINT",
                       help="fine-tune: a new run starting from this checkpoint's networks (imitation skipped)")
    train.add_argument("--checkpoint-every", type=int, default=10, help="iterations between checkpoints")
    train.add_argument("--max-minutes", type=float, default=None,
                       help="stop (with a checkpoint) after this wall time; --resume continues")
    train.add_argument("--keep-checkpoints", action="store_true",
                       help="also keep every checkpoint as checkpoint_it<N>.pt (to evaluate earlier policies)")
    train.add_argument("--eval-every", type=int, default=0, metavar="ITERATIONS",
                       help="evaluate the deterministic policy every this many iterations (0: never) on "
                            "--eval-episodes episodes at --eval-seed: eval_return, eval_collision_free in the CSV; "
                            "the best collision-free evaluation so far is kept as checkpoint_best.pt")
    train.add_argument("--eval-episodes", type=int, default=8, help="episodes of each periodic evaluation")
    train.add_argument("--eval-seed", type=int, default=500,
                       help="seed of the periodic evaluation (a validation seed: keep it apart from the final one)")
    train.add_argument("--track", default=None, metavar="FILE",
                       help="testbed scenario: drive on this map instead of the figure-eight (a track file, "
                            "shared/tracks/*.toml, or a built-in name); the same as --env track=FILE")
    train.add_argument("--no-tensorboard", action="store_true", help="CSV log only")
    train.add_argument("--quiet", action="store_true", help="no progress bar")

    ev = sub.add_parser("evaluate", help=COMMANDS["evaluate"])
    who = ev.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", type=pathlib.Path, help="a train checkpoint.pt")
    who.add_argument("--onnx", type=pathlib.Path, help="an exported policy (run through onnxruntime)")
    who.add_argument("--controller", choices=["cacc", "idm", "barrier"],
                     help="a classical controller of the simulator, or barrier: full along-track demand through "
                          "the learners' safety layer (its headway: --safety-headway-s), the baseline a learned "
                          "policy behind that layer has to beat")
    ev.add_argument("--safety-headway-s", type=float, default=None,
                    help="--controller barrier: the safety layer's headway (default: train's 0.6 s; the shipped "
                         "ring model's is 0.4)")
    ev.add_argument("--scenario", help="default: the checkpoint's or the model's scenario (testbed otherwise)")
    ev.add_argument("--episodes", type=int, default=20)
    ev.add_argument("--num-envs", type=int, default=10, help="episodes run in parallel")
    ev.add_argument("--num-agents", type=int, default=None)
    ev.add_argument("--seed", type=int, default=1000, help="evaluation seed (distinct from training seeds)")
    ev.add_argument("--no-belief", action="store_true", help="evaluate with the no-belief observation")
    ev.add_argument("--no-dgc", action="store_true", help="evaluate with raw actions (no feedback linearization)")
    ev.add_argument("--env", dest="env_kwargs", action="append", default=[], metavar="KEY=JSON",
                    help="scenario keyword, e.g. --env horizon_s=20 (repeatable)")
    ev.add_argument("--comm", action="append", default=[], metavar="NAME=VALUE",
                    help="radio override at evaluation, e.g. --comm delay_mean_s=0.1 --comm loss=0.2 (repeatable; "
                         "trainer.sim.comms.CommConfig)")
    ev.add_argument("--stochastic", action="store_true",
                    help="with --checkpoint: the policy as it explores in training (its std, the noise held for "
                         "the run's --noise-hold-steps) instead of its mean; the gap between the two shows how much "
                         "a policy has adapted to its own exploration noise")
    ev.add_argument("--json", type=pathlib.Path, help="write per-episode and aggregated metrics here")
    ev.add_argument("--sumo", action="store_true",
                    help="judge in SUMO instead (ring scenario): the ONNX policy (and/or --controller cacc) against "
                         "SUMO's IDM and CACC on the same network and cars, --episodes seeds from --seed "
                         "(trainer/sumo_judge.py; needs the judge extra: eclipse-sumo, libsumo)")
    ev.add_argument("--sumo-controllers", nargs="+", default=None, metavar="NAME",
                    help="SUMO judge: which of policy, barrier (the --onnx model's safety layer at full demand), cacc, "
                         "sumo-idm, sumo-cacc (default: all that apply)")
    ev.add_argument("--sumo-seconds", type=float, default=60.0, help="SUMO judge: seconds per run (default 60)")
    ev.add_argument("--plot", type=pathlib.Path, default=None,
                    help="SUMO judge: PNG of the mean speed and the speed spread over time (first seed)")

    pl = sub.add_parser("plot", help=COMMANDS["plot"])
    pl.add_argument("csv", nargs="+", type=pathlib.Path, help="progress.csv files (seeds of one label are pooled)")
    pl.add_argument("--metric", default="episode_return", help="column to plot")
    pl.add_argument("--out", type=pathlib.Path, default=pathlib.Path("curves.png"))
    pl.add_argument("--title", default=None)
    pl.add_argument("--reference", action="append", default=[], metavar="SCENARIO:LABEL=VALUE",
                    help="a dashed reference line, e.g. --reference testbed:CACC=161.2 (repeatable)")
    pl.add_argument("--ylim", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                    help="the y-axis range (default: matplotlib's, which early collapsing runs can stretch)")

    ex = sub.add_parser("export", help=COMMANDS["export"])
    ex.add_argument("--checkpoint", type=pathlib.Path, required=True)
    ex.add_argument("--out", type=pathlib.Path, required=True)
    ex.add_argument("--check", type=int, default=10_000, help="observations compared onnxruntime vs torch (0: skip)")

    se = sub.add_parser("select", help=COMMANDS["select"],
                        description="A run's periodic validation (--eval-episodes, often 4) is noisy: its best "
                                    "iteration is partly luck. This re-runs the top kept checkpoints "
                                    "(train --keep-checkpoints) on more episodes of the validation seed and copies "
                                    "the best collision-free one to checkpoint_selected.pt. Use a seed kept apart "
                                    "from the one you report on.")
    se.add_argument("--run-dir", type=pathlib.Path, required=True, help="a train run folder")
    se.add_argument("--top", type=int, default=5, help="candidates: the kept checkpoints of the best logged "
                                                       "collision-free validations (default 5)")
    se.add_argument("--episodes", type=int, default=16, help="episodes per candidate (default 16)")
    se.add_argument("--seed", type=int, default=500, help="validation seed (default 500, train's --eval-seed)")
    se.add_argument("--json", type=pathlib.Path, default=None, help="also write the table here (default: "
                                                                    "<run-dir>/selection.json)")

    from marlcc.trainer.ecosystem import baseline

    baseline.add_options(sub.add_parser("baseline", help=COMMANDS["baseline"]))

    from marlcc.trainer import experiments

    experiments.add_options(sub.add_parser("experiment", help=COMMANDS["experiment"].replace("%", "%%"),
                                           description=experiments.__doc__,
                                           formatter_class=argparse.RawDescriptionHelpFormatter))
    pt = sub.add_parser("plot-track", help=COMMANDS["plot-track"])
    pt.add_argument("track", help="testbed, ring, or a track file (.toml)")
    pt.add_argument("--out", type=pathlib.Path, default=None, help="PNG to write (default <track name>.png)")
    pt.add_argument("--cars", type=int, default=5, help="cars on the starting grid drawn (default 5)")
    return parser


# -- train ------------------------------------------------------------------------------------------
CSV_FIELDS = ("iteration", "global_step", "wall_s", "episode_return", "episodes", "episode_collisions",
              "mean_step_reward", "policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac",
              "explained_variance", "explained_variance_private", "value_clipfrac", "value_clipfrac_first",
              "policy_std", "early_stop", "credit_explained_variance", "credit_weight", "credit_abs_mean", "q_loss",
              "episode_length", "frames_per_s", "rollout_s", "update_s", "credit_s", "learning_rate", "bc_loss",
              "critic_loss", "actor_loss", "q_mean", "gradient_steps", "replay_frames",  # maddpg
              "eval_return", "eval_collision_free")


INTERRUPTED_EXIT = 130
"""`train`'s exit status when Ctrl-C or SIGTERM stopped it (the checkpoint is written): not a finished run, so a
sweep that called it stops too instead of evaluating the half-trained run and going on."""
RESUMABLE_CHANGES = ("total_env_steps", "torch_threads", "compile_sim")
"""Settings a resumed run may change (a larger budget continues training)."""


def progress_line(it: int, total: int, stats: dict[str, float], elapsed_s: float, width: int = 24) -> str:
    frac = it / max(1, total)
    bar = "#" * int(frac * width) + "." * (width - int(frac * width))
    eta = elapsed_s / frac * (1 - frac) if frac > 0 else math.nan
    ret = stats.get("episode_return", math.nan)
    col = stats.get("episode_collisions", math.nan)
    return (f"\r[{bar}] {100 * frac:5.1f}% it {it}/{total} frames {int(stats['global_step']):,} "
            f"return {ret:9.2f} coll/ep {col:5.2f} {stats['frames_per_s']:6.0f} f/s eta {eta / 60:5.1f} min")


def _csv_row(stats: dict[str, float], wall_s: float) -> dict[str, Any]:
    row = {k: stats.get(k, "") for k in CSV_FIELDS}
    row["wall_s"] = round(wall_s, 2)
    return row


def clean_validations(csv_path: pathlib.Path, episodes: int | None = None) -> dict[int, float]:
    """Iteration -> eval_return of a run's CSV, for the evaluations with every one of `episodes` episodes
    collision-free (None: as many as the cleanest evaluation of the run had)."""
    with csv_path.open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r.get("eval_return") and r.get("eval_collision_free")]
    if episodes is None:
        episodes = max((float(r["eval_collision_free"]) for r in rows), default=0)
    return {int(r["iteration"]): float(r["eval_return"]) for r in rows
            if float(r["eval_collision_free"]) == episodes and episodes > 0}


def best_validation(csv_path: pathlib.Path, episodes: int) -> float:
    """The best eval_return of a run's CSV among evaluations with every one of `episodes` episodes
    collision-free (-inf if none): what checkpoint_best.pt holds, when a run is resumed."""
    return max(clean_validations(csv_path, episodes).values(), default=-math.inf)


def selection_candidates(validations: dict[int, float], kept: set[int], top: int) -> list[int]:
    """The iterations of the `top` best logged validations that have a kept checkpoint, best first (ties:
    the earlier iteration)."""
    ranked = sorted((it for it in validations if it in kept), key=lambda it: (-validations[it], it))
    return ranked[:top]


def selected(results: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The candidate with the highest re-validated return among those with no collision (None if none)."""
    clean = [r for r in results if r["collision_free"] == r["episodes"]]
    return max(clean, key=lambda r: (r["return"], -r["iteration"]), default=None)


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def settings_diff(args: Any, saved: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """The training settings in which `args` (ppo.Args) differ from a checkpoint's saved args, as {name: (saved,
    now)}; fields added since the checkpoint take their defaults, and RESUMABLE_CHANGES do not count."""
    from marlcc.trainer.algos import ppo

    now = dataclasses.asdict(args)
    before = {**dataclasses.asdict(ppo.Args()), **saved}
    return {k: (before[k], v) for k, v in now.items() if before[k] != v and k not in RESUMABLE_CHANGES}


def train_settings(argv: list[str]) -> Any:
    """The ppo.Args a `marlcc-train train ...` command line trains with."""
    return _train_args(build_parser().parse_args(argv))


def _train_args(ns: argparse.Namespace) -> Any:
    from marlcc.trainer.algos import ppo

    fields = {f.name for f in dataclasses.fields(ppo.Args)}
    values = {k: v for k, v in vars(ns).items() if k in fields}
    values["env_kwargs"] = _parse_env_kwargs(ns.env_kwargs)
    if ns.track is not None:
        if values.get("scenario") != "testbed":
            raise SystemExit(f"marlcc-train: --track works with --scenario testbed, not {values.get('scenario')!r}")
        values["env_kwargs"]["track"] = ns.track
    values["reward_weights"] = _parse_env_kwargs(ns.reward_weights)
    values["comm"] = _parse_env_kwargs(ns.comm)
    if values.get("total_env_steps") is None:
        values.pop("total_env_steps")
    return ppo.Args(**values)


def cmd_train(ns: argparse.Namespace, out: TextIO = sys.stderr) -> int:
    import torch

    from marlcc.trainer.algos import ppo

    args = _train_args(ns)
    run_dir = ns.run_dir or ns.runs_root / args.run_name
    ckpt_path = run_dir / "checkpoint.pt"
    if ckpt_path.exists() and not ns.resume:
        raise SystemExit(f"marlcc-train: {ckpt_path} exists; pass --resume to continue it or choose --run-dir")
    ckpt = torch.load(ckpt_path, weights_only=False) if ns.resume and ckpt_path.exists() else None
    if ckpt is not None:
        diff = settings_diff(args, ckpt["args"])
        if diff:
            raise SystemExit(f"marlcc-train: --resume with different settings {diff} (checkpoint, now)")
    run_dir.mkdir(parents=True, exist_ok=True)
    from marlcc.trainer.algos import make_learner

    learner = make_learner(args)
    wall_offset = 0.0
    if ckpt is not None:
        learner.load_state_dict(ckpt)
        wall_offset = ckpt.get("wall_s", 0.0)
        print(f"resumed {ckpt_path} at iteration {learner.iteration}", file=out)
    elif ns.init_from is not None:
        learner.init_from(torch.load(ns.init_from, weights_only=False), source=str(ns.init_from))
        print(f"fine-tuning from {ns.init_from}", file=out)
    (run_dir / "args.json").write_text(json.dumps(dataclasses.asdict(args), indent=2))
    writer = None
    if not ns.no_tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run_dir / "tb"))
    csv_path = run_dir / "progress.csv"
    new_csv = not csv_path.exists() or ckpt is None
    if not new_csv:  # rows logged after the checkpoint are redone: drop them
        with csv_path.open(newline="") as fh:
            kept = [r for r in csv.DictReader(fh) if int(r["iteration"]) <= learner.iteration]
        with csv_path.open("w", newline="") as fh:
            log = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
            log.writeheader()
            log.writerows(kept)
    start = time.monotonic()
    eval_env = None
    if ns.eval_every > 0:
        from marlcc.trainer import evaluate

        eval_args = dataclasses.replace(args, num_envs=ns.eval_episodes, seed=ns.eval_seed)
        eval_env = ppo.make_env(eval_args)

    def periodic_evaluation() -> dict[str, float]:
        policy = evaluate.actor_policy(learner.agent.actor, eval_env.action_scale)
        episodes = evaluate.run_episodes(eval_env, policy, ns.eval_episodes, ns.eval_seed)
        agg = evaluate.aggregate(episodes)
        return {"eval_return": agg["return"]["mean"], "eval_collision_free": agg["collision_free_episodes"]}

    def save(path: pathlib.Path = ckpt_path) -> None:
        state = learner.state_dict()
        state["wall_s"] = wall_offset + time.monotonic() - start
        torch.save(state, path.with_suffix(".tmp"))
        path.with_suffix(".tmp").replace(path)
        if ns.keep_checkpoints and path == ckpt_path:
            torch.save(state, run_dir / f"checkpoint_it{learner.iteration}.pt")

    best_path = run_dir / "checkpoint_best.pt"
    best = best_validation(csv_path, ns.eval_episodes) if not new_csv else -math.inf

    with csv_path.open("w" if new_csv else "a", newline="") as fh:
        log = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        if new_csv:
            log.writeheader()
        signal.signal(signal.SIGTERM, _raise_interrupt)
        interrupted = False
        while not learner.done:
            try:
                stats = learner.iterate()
            except KeyboardInterrupt:
                print(f"\ninterrupted at iteration {learner.iteration}; checkpoint written, --resume continues",
                      file=out)
                interrupted = True
                break
            if eval_env is not None and learner.iteration % ns.eval_every == 0:
                stats.update(periodic_evaluation())
                if stats["eval_collision_free"] == ns.eval_episodes and stats["eval_return"] > best:
                    best = stats["eval_return"]
                    save(best_path)  # selection on the validation seed: report on another one
            wall = wall_offset + time.monotonic() - start
            log.writerow(_csv_row(stats, wall))
            fh.flush()
            if writer is not None:
                for key, val in stats.items():
                    if isinstance(val, int | float) and math.isfinite(val):
                        writer.add_scalar(key, val, int(stats["global_step"]))
            if not ns.quiet:
                print(progress_line(learner.iteration, args.num_iterations, stats, time.monotonic() - start),
                      end="", file=out, flush=True)
            if learner.iteration % ns.checkpoint_every == 0:
                save()
            if ns.max_minutes is not None and time.monotonic() - start > 60 * ns.max_minutes:
                print(f"\nstopped after {ns.max_minutes} min at iteration {learner.iteration}; --resume continues",
                      file=out)
                break
    save()
    if writer is not None:
        writer.close()
    print(f"\n{run_dir}: {learner.iteration} iterations, {learner.global_step:,} frames", file=out)
    return INTERRUPTED_EXIT if interrupted else 0


# -- evaluate / plot / export -------------------------------------------------------------------------
def cmd_evaluate(ns: argparse.Namespace) -> int:
    from marlcc.trainer import evaluate

    ns.env_kwargs = _parse_env_kwargs(ns.env_kwargs)
    ns.comm = _parse_env_kwargs(ns.comm)
    if ns.stochastic and (ns.checkpoint is None or ns.sumo):
        raise SystemExit("marlcc-train evaluate: --stochastic is a checkpoint's exploring policy in this simulator: "
                         "give --checkpoint, without --sumo")
    if ns.sumo:
        from marlcc.trainer import sumo_judge

        try:
            report = sumo_judge.judge_cli(ns)
        except sumo_judge.SumoError as err:
            print(f"marlcc-train evaluate --sumo: {err}", file=sys.stderr)
            return 2
        print(report["table"])
    else:
        report = evaluate.evaluate_cli(ns)
        print(evaluate.format_report(report))
    if ns.json:
        ns.json.parent.mkdir(parents=True, exist_ok=True)
        ns.json.write_text(json.dumps(report, indent=2))
    return 0


def cmd_plot(ns: argparse.Namespace) -> int:
    from marlcc.trainer import plots

    references: dict[str, dict[str, float]] = {}
    for item in ns.reference:
        scenario, _, assignment = item.partition(":")
        label, sep, value = assignment.partition("=")
        try:
            references.setdefault(scenario, {})[label] = float(value)
        except ValueError:
            raise SystemExit(f"marlcc-train plot: --reference expects SCENARIO:LABEL=VALUE, got {item!r}") from None
        if not (sep and scenario and label):
            raise SystemExit(f"marlcc-train plot: --reference expects SCENARIO:LABEL=VALUE, got {item!r}")
    plots.plot_curves(ns.csv, ns.out, metric=ns.metric, title=ns.title, references=references,
                      ylim=tuple(ns.ylim) if ns.ylim else None)
    print(f"wrote {ns.out}")
    return 0


def cmd_export(ns: argparse.Namespace) -> int:
    import torch

    from marlcc.trainer import export
    from marlcc.trainer.algos import ppo

    ckpt = torch.load(ns.checkpoint, weights_only=False)
    actor = ppo.actor_from_checkpoint(ckpt)
    a = ppo.Args(**ckpt["args"])
    label = "_".join([a.algorithm, *[t for t, on in (("noshap", a.no_shapley), ("nobelief", a.no_belief),
                                                       ("nodgc", a.no_dgc)) if on]])
    from marlcc.shared.policy_meta import PolicyInterface

    # ppo.make_env always trains with the simulator's lane-keeping assist on (SimConfig default)
    interface = PolicyInterface("raw" if a.no_dgc else "virtual_control", "raw" if a.no_belief else "belief", True)
    training = dict(ckpt.get("provenance")
                    or {"algorithm": a.algorithm, "note": "checkpoint written before provenance"})
    if a.algorithm != "maddpg":  # a run from before --stagger-starts existed started its envs together
        training.setdefault("stagger_starts", bool(ckpt["args"].get("stagger_starts", False)))
    path = export.export_actor(actor, ns.out, a.scenario, label, ckpt["action_scale"], interface=interface,
                               training=training)
    print(f"wrote {path} ({path.stat().st_size:,} bytes)")
    if ns.check:
        check = export.export_check(actor, path, count=ns.check)
        print(f"on {ns.check} observations, max |diff| to the float64 actor: onnxruntime {check.onnx_error:.2e}, "
              f"float32 torch {check.torch_error:.2e} (onnxruntime vs torch {check.onnx_vs_torch:.2e})")
        if not check.ok:
            print("marlcc-train export: the model is less exact than float32 torch (over twice its rounding, "
                  "or 1e-3)", file=sys.stderr)
            return 1
    return 0


def cmd_select(ns: argparse.Namespace) -> int:
    import shutil

    from marlcc.trainer import evaluate

    csv_path = ns.run_dir / "progress.csv"
    if ns.top < 1 or ns.episodes < 1:
        raise SystemExit("marlcc-train select: --top and --episodes must be at least 1")
    if not csv_path.exists():
        raise SystemExit(f"marlcc-train select: {csv_path} not found (a train --run-dir)")
    kept = {int(p.stem.removeprefix("checkpoint_it")) for p in ns.run_dir.glob("checkpoint_it*.pt")
            if p.stem.removeprefix("checkpoint_it").isdigit()}
    validations = clean_validations(csv_path)
    candidates = selection_candidates(validations, kept, ns.top)
    if not candidates:
        raise SystemExit(f"marlcc-train select: no kept checkpoint of a collision-free validation in {ns.run_dir} "
                         f"({len(validations)} clean validations, {len(kept)} kept checkpoints: train with "
                         "--eval-every and --keep-checkpoints, the same period for both)")
    print(f"{ns.run_dir}: re-validating {len(candidates)} checkpoints on {ns.episodes} episodes of seed {ns.seed}")
    env_kwargs = json.loads((ns.run_dir / "args.json").read_text()).get("env_kwargs") or {}
    env_options = [x for k, v in env_kwargs.items() for x in ("--env", f"{k}={json.dumps(v)}")]
    results = []
    for it in candidates:
        path = ns.run_dir / f"checkpoint_it{it}.pt"
        ev_ns = build_parser().parse_args(["evaluate", "--checkpoint", str(path), "--episodes", str(ns.episodes),
                                           "--num-envs", str(ns.episodes), "--seed", str(ns.seed), *env_options])
        ev_ns.env_kwargs, ev_ns.comm = _parse_env_kwargs(ev_ns.env_kwargs), {}
        agg = evaluate.evaluate_cli(ev_ns)["aggregate"]
        results.append({"iteration": it, "checkpoint": str(path), "logged_return": validations[it],
                        "return": agg["return"]["mean"], "return_min": agg["return"]["min"],
                        "episodes": agg["episodes"], "collision_free": agg["collision_free_episodes"]})
        r = results[-1]
        print(f"  iteration {it:>4}: logged {r['logged_return']:8.2f}  re-validated {r['return']:8.2f} "
              f"(min {r['return_min']:.2f}), {r['collision_free']}/{r['episodes']} collision-free", flush=True)
    best = selected(results)
    report = {"run_dir": str(ns.run_dir), "seed": ns.seed, "episodes": ns.episodes, "candidates": results,
              "selected": best}
    out = ns.json or ns.run_dir / "selection.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    if best is None:
        print(f"no candidate was collision-free on all {ns.episodes} episodes; nothing selected ({out})",
              file=sys.stderr)
        return 1
    shutil.copyfile(best["checkpoint"], ns.run_dir / "checkpoint_selected.pt")
    print(f"selected iteration {best['iteration']} ({best['return']:.2f}): {ns.run_dir / 'checkpoint_selected.pt'}"
          f"; table in {out}")
    return 0


def cmd_baseline(ns: argparse.Namespace) -> int:
    from marlcc.trainer.ecosystem import baseline

    return baseline.main(ns)


def cmd_experiment(ns: argparse.Namespace) -> int:
    from marlcc.trainer import experiments

    return experiments.main(ns)


def cmd_plot_track(ns: argparse.Namespace) -> int:
    from marlcc.shared.track import by_name, start_grid
    from marlcc.trainer import plots

    try:
        track = by_name(ns.track)
    except ValueError as exc:
        raise SystemExit(f"marlcc-train plot-track: {exc}") from None
    out = plots.plot_track(track, ns.out or pathlib.Path(f"{track.name}.png"), start_grid(track, ns.cars))
    print(f"{track.name}: lap {track.length_m:.2f} m, lane {track.lane_width_m:g} m, "
          f"{len(track.conflict_points)} crossing(s); wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    handlers = {"train": cmd_train, "evaluate": cmd_evaluate, "plot": cmd_plot, "export": cmd_export,
                "select": cmd_select, "baseline": cmd_baseline, "plot-track": cmd_plot_track,
                "experiment": cmd_experiment}
    return handlers[ns.command](ns)


if __name__ == "__main__":
    sys.exit(main())
