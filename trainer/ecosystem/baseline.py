"""Outside baselines: BenchMARL's algorithms trained on a fleet scenario (`marlcc-train baseline`).

    marlcc-train baseline --library benchmarl --algorithm mappo --scenario testbed --budget 200000
    marlcc-train evaluate --onnx runs/testbed_benchmarl_mappo_s1/policy.onnx

`trainer.ecosystem.benchmarl_runner.run` builds a BenchMARL `Experiment` on `FleetTask` with the settings
of `BaselineArgs` (by default the batch, epochs, minibatches and gamma of our PPO, so frames mean the same on
both sides, and BenchMARL's own learning rate), trains it (a NaN or inf loss stops it with an error), and
writes into the run directory: BenchMARL's own folder (its CSV logs, config and checkpoint), `progress.csv`
in `marlcc-train train`'s columns (for `marlcc-train plot`), `summary.json` (frames, wall time, frames/s,
BenchMARL's last evaluation) and `policy.onnx`: the deterministic policy of the shared-parameter actor,
exported with the layout metadata like ours, after a check that it reproduces BenchMARL's own deterministic
action.

The paper's MADDPG baseline: `--algorithm maddpg --memory-size 500000 --train-batch-size 256`. BenchMARL's
MADDPG explores with annealed additive Gaussian noise, not Ornstein-Uhlenbeck noise (not configurable there).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
from dataclasses import dataclass, field
from typing import Any

LIBRARIES = ("benchmarl",)
ALGORITHMS = ("mappo", "ippo", "maddpg", "masac", "qmix")


@dataclass
class BaselineArgs:
    library: str = "benchmarl"
    """the outside library (benchmarl)"""
    algorithm: str = "mappo"
    """BenchMARL algorithm: mappo, ippo, maddpg, masac or qmix (qmix on the discrete ACTION_GRID)"""
    scenario: str = "testbed"
    """simulator scenario (testbed, ring, intersection, merge)"""
    seed: int = 1
    """BenchMARL's experiment seed (torch, and the simulator's copies)"""
    total_env_steps: int = 1_000_000
    """training budget in environment frames (one frame = one step of one env, all agents), as marlcc-train train"""
    num_envs: int = 64
    """parallel environments E of the batched env"""
    num_steps: int = 64
    """vector steps per collected batch (frames per iteration = num_envs * num_steps)"""
    update_epochs: int = 10
    """on-policy: passes over each batch (with num_minibatches: BenchMARL's n_minibatch_iters = epochs x minibatches)"""
    num_minibatches: int = 16
    """on-policy: minibatches per pass"""
    gamma: float = 0.995
    """discount factor (ours)"""
    learning_rate: float = 5e-5
    """Adam learning rate (BenchMARL's default; ours is 3e-4). BenchMARL's PPO normalises no advantage and
    bounds no scale: at 3e-4 its MAPPO on testbed diverged (KL 0.4-5 per update, a NaN loss at iteration 7)"""
    reward: str = ""
    """team or local ('' : local for ippo, as our IPPO; team otherwise)"""
    memory_size: int = 1_000_000
    """off-policy: replay buffer size in frames"""
    train_batch_size: int = 128
    """off-policy: frames per gradient step"""
    optimizer_steps: int = 1000
    """off-policy: gradient steps per collected batch"""
    eval_episodes: int = 10
    """episodes of BenchMARL's own evaluation (0: none)"""
    eval_every: int = 0
    """iterations between BenchMARL's evaluations (0: only after the last iteration)"""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """scenario keyword arguments (e.g. horizon_s)"""
    torch_threads: int = 0
    """torch intra-op threads (0: torch's default)"""

    def __post_init__(self) -> None:
        if self.library not in LIBRARIES:
            raise ValueError(f"library {self.library!r}: choose one of {LIBRARIES}")
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm {self.algorithm!r}: choose one of {ALGORITHMS}")
        if self.reward not in ("", "team", "local"):
            raise ValueError(f"reward {self.reward!r}: choose team or local")
        from marlcc.trainer.env_api import check_rollout_budget

        check_rollout_budget(self, ("num_envs", "num_steps", "update_epochs", "num_minibatches", "total_env_steps"))

    @property
    def frames_per_iteration(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def num_iterations(self) -> int:
        return self.total_env_steps // self.frames_per_iteration

    @property
    def reward_mode(self) -> str:
        return self.reward or ("local" if self.algorithm == "ippo" else "team")

    @property
    def run_name(self) -> str:
        return f"{self.scenario}_{self.library}_{self.algorithm}_s{self.seed}"


def add_options(parser: argparse.ArgumentParser) -> None:
    """`marlcc-train baseline`'s options: every `BaselineArgs` field, its docstring the help."""
    from marlcc.trainer.cli import _field_docs

    docs = _field_docs(BaselineArgs)
    for f in dataclasses.fields(BaselineArgs):
        flag = "--" + f.name.replace("_", "-")
        if f.name == "env_kwargs":
            parser.add_argument("--env", dest="env_kwargs", action="append", default=[], metavar="KEY=JSON",
                                help="scenario keyword, e.g. --env horizon_s=20 (repeatable)")
            continue
        choices = {"library": LIBRARIES, "algorithm": ALGORITHMS, "reward": ("", "team", "local")}.get(f.name)
        kind = (lambda s: int(float(s))) if isinstance(f.default, int) else type(f.default)
        parser.add_argument(flag, dest=f.name, type=kind, default=f.default, choices=choices,
                            help=f"{docs.get(f.name, '')} (default: {f.default!r})")
    parser.add_argument("--budget", dest="total_env_steps", type=lambda s: int(float(s)),
                        help="alias of --total-env-steps (environment frames)")
    parser.add_argument("--run-dir", type=pathlib.Path, help="output folder (default <runs-root>/<scenario>_<library>_"
                                                             "<algorithm>_s<seed>)")
    parser.add_argument("--runs-root", type=pathlib.Path, default=pathlib.Path("runs"), help="parent of run folders")


def main(ns: argparse.Namespace) -> int:
    """`marlcc-train baseline`: train, export, print the summary."""
    from marlcc.trainer.cli import _parse_env_kwargs

    values = {f.name: getattr(ns, f.name) for f in dataclasses.fields(BaselineArgs)}
    values["env_kwargs"] = _parse_env_kwargs(ns.env_kwargs)
    try:
        args = BaselineArgs(**values)
    except ValueError as err:
        raise SystemExit(f"marlcc-train baseline: {err}") from None
    try:
        from marlcc.trainer.ecosystem import benchmarl_runner
    except ImportError as err:
        raise SystemExit(f"marlcc-train baseline: {err.name} is missing; install the ecosystem extra: "
                         "pip install 'marlcc[train,ecosystem]'") from None
    run_dir = ns.run_dir or ns.runs_root / args.run_name
    try:
        summary = benchmarl_runner.run(args, run_dir)
    except benchmarl_runner.Diverged as err:
        raise SystemExit(f"marlcc-train baseline: {err}; progress so far: {run_dir / 'progress.csv'}") from None
    print(json.dumps(summary, indent=2), file=sys.stdout)
    print(f"evaluate: marlcc-train evaluate --onnx {summary['policy']}", file=sys.stderr)
    return 0
