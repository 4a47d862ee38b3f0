"""BenchMARL's side of `marlcc-train baseline` (`trainer.ecosystem.baseline`): the experiment, the progress log,
the export of its actor (needs the ecosystem extra)."""

from __future__ import annotations

import csv
import dataclasses
import json
import pathlib
import time
from typing import Any

import torch
from benchmarl.experiment.callback import Callback
from torch import nn

from marlcc.trainer.ecosystem.baseline import BaselineArgs
from marlcc.trainer.ecosystem.torchrl_env import ACTION_GRID, GROUP

DISCRETE = ("qmix",)
CSV_FIELDS = ("iteration", "global_step", "wall_s", "episode_return", "episodes", "frames_per_s", "approx_kl",
              "clipfrac")
"""`marlcc-train train`'s progress.csv columns that BenchMARL's losses give (approx_kl, clipfrac: PPO only)."""


class Diverged(RuntimeError):
    """A BenchMARL loss became NaN or inf: the run cannot recover (its parameters are NaN from there on)."""


def check_losses(training_td, iteration: int) -> None:
    """Raise `Diverged` naming the first non-finite loss of an iteration's stacked training values."""
    for key, value in training_td.items(True, True):
        name = key if isinstance(key, str) else key[-1]
        if name.startswith("loss") and not bool(torch.isfinite(value).all()):
            raise Diverged(f"BenchMARL's loss {name} is NaN or inf at iteration {iteration}: the run diverged "
                           "(try a smaller --learning-rate or fewer --update-epochs)")


def experiment_config(args: BaselineArgs, save_folder: pathlib.Path):
    """BenchMARL's ExperimentConfig: its YAML defaults with the budget, batch and optimizer of `args`."""
    from benchmarl.experiment import ExperimentConfig

    cfg = ExperimentConfig.get_from_yaml()
    frames = args.frames_per_iteration
    cfg.sampling_device = cfg.train_device = cfg.buffer_device = "cpu"
    cfg.gamma, cfg.lr = args.gamma, args.learning_rate
    cfg.max_n_frames, cfg.max_n_iters = args.num_iterations * frames, None
    cfg.on_policy_collected_frames_per_batch = cfg.off_policy_collected_frames_per_batch = frames
    cfg.on_policy_n_envs_per_worker = cfg.off_policy_n_envs_per_worker = args.num_envs
    cfg.on_policy_n_minibatch_iters = args.update_epochs * args.num_minibatches
    cfg.on_policy_minibatch_size = max(1, frames // args.num_minibatches)
    cfg.off_policy_memory_size, cfg.off_policy_train_batch_size = args.memory_size, args.train_batch_size
    cfg.off_policy_n_optimizer_steps = args.optimizer_steps
    cfg.evaluation = args.eval_episodes > 0
    cfg.evaluation_episodes = max(1, args.eval_episodes)
    cfg.evaluation_interval = frames * (args.eval_every if args.eval_every > 0 else args.num_iterations)
    cfg.render = False
    cfg.loggers = ["csv"]
    cfg.create_json = True
    cfg.save_folder = str(save_folder)
    cfg.checkpoint_at_end, cfg.checkpoint_interval = True, 0
    return cfg


def algorithm_config(name: str):
    from benchmarl import algorithms

    classes = {"mappo": algorithms.MappoConfig, "ippo": algorithms.IppoConfig, "maddpg": algorithms.MaddpgConfig,
               "masac": algorithms.MasacConfig, "qmix": algorithms.QmixConfig}
    return classes[name].get_from_yaml()


class DeterministicActor(nn.Module):
    """BenchMARL's shared-parameter actor as a plain module: observation [B, obs_dim] -> action [B, 2] in [-1, 1]
    (the network, then the deterministic action of the algorithm's distribution; QMIX: the grid action of the
    largest Q-value)."""

    def __init__(self, net: nn.Module, head: str) -> None:
        super().__init__()
        self.net, self.head = net, head
        self.register_buffer("grid", ACTION_GRID.clone())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.net(obs)
        if self.head == "argmax":
            return self.grid[out.argmax(-1)]
        loc = out[..., : self.grid.shape[1]]
        return torch.tanh(loc) if self.head == "tanh" else loc.clamp(-1.0, 1.0)


def actor_of(experiment, algorithm: str) -> DeterministicActor:
    """The deterministic actor of a trained BenchMARL experiment, checked against BenchMARL's own policy."""
    from benchmarl.models.mlp import Mlp
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    if not experiment.config.share_policy_params:
        raise ValueError("export needs share_policy_params=True (one actor for every car)")
    policy = experiment.group_policies[GROUP]
    model = next(m for m in policy.modules() if isinstance(m, Mlp))
    net = model.mlp.get_stateful_net(copy=True)
    if algorithm in DISCRETE:
        head = "argmax"
    elif algorithm == "maddpg":
        head = "tanh" if experiment.algorithm_config.use_tanh_mapping else "clamp"
    else:
        head = "tanh" if experiment.algorithm_config.use_tanh_normal else "clamp"
    actor = DeterministicActor(net, head).eval()
    env = experiment.test_env
    obs = env.reset()[GROUP, "observation"]
    probe = TensorDict({GROUP: TensorDict(observation=obs, batch_size=obs.shape[:2])}, batch_size=obs.shape[:1])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        theirs = policy(probe)[GROUP, "action"]
        ours = actor(obs)
    if algorithm in DISCRETE:
        theirs = ACTION_GRID[theirs.long()]
    dev = float((theirs - ours).abs().max())
    if dev > 1e-5:
        raise RuntimeError(f"the exported actor differs from BenchMARL's deterministic policy by {dev:.2e}")
    return actor


def episode_return(rollout) -> float:
    """Team return of an evaluation rollout [T] up to its first done (the learners' mean reward, summed)."""
    done = rollout["next", "done"].reshape(-1).nonzero()
    end = int(done[0]) + 1 if done.numel() else rollout.shape[0]
    return float(rollout["next", GROUP, "reward"][:end].mean(-2).sum())


class ProgressLog(Callback):
    """A BenchMARL callback writing `marlcc-train train`'s progress.csv columns after each iteration's update
    (episode_return: the mean team return of the episodes that ended in the batch, from BenchMARL's RewardSum;
    wall_s: training time since the experiment's setup, BenchMARL's evaluations excluded) and keeping the
    returns of BenchMARL's last evaluation."""

    def __init__(self, path: pathlib.Path) -> None:
        super().__init__()
        self.path, self.iteration, self.frames = path, 0, 0
        self.start = self.last_time = time.monotonic()
        self.eval_s = self.train_s = 0.0
        self.pending: dict[str, Any] = {}
        self.eval_returns: list[float] = []
        """BenchMARL's last evaluation: each episode's team return (cut at its first done, as its logger does)."""
        with path.open("w", newline="") as fh:
            csv.DictWriter(fh, fieldnames=CSV_FIELDS).writeheader()

    def on_setup(self) -> None:
        self.start = self.last_time = time.monotonic()

    def on_batch_collected(self, batch) -> None:
        done = batch["next", "done"].squeeze(-1)
        returns = batch["next", GROUP, "episode_reward"].mean(-2).squeeze(-1)[done]
        self.pending = {"frames": batch.numel(), "episodes": int(returns.numel()),
                        "episode_return": float(returns.mean()) if returns.numel() else ""}

    def on_train_end(self, training_td, group: str) -> None:
        now = time.monotonic()
        self.iteration += 1
        self.frames += self.pending["frames"]
        mean = {k: float(training_td[k].float().mean()) for k in ("kl_approx", "clip_fraction")
                if k in training_td.keys()}
        row = {"iteration": self.iteration, "global_step": self.frames,
               "wall_s": round(now - self.start - self.eval_s, 2), "episode_return": self.pending["episode_return"],
               "episodes": self.pending["episodes"],
               "frames_per_s": round(self.pending["frames"] / max(now - self.last_time, 1e-9), 1),
               "approx_kl": mean.get("kl_approx", ""), "clipfrac": mean.get("clip_fraction", "")}
        self.last_time, self.train_s = now, row["wall_s"]
        with self.path.open("a", newline="") as fh:
            csv.DictWriter(fh, fieldnames=CSV_FIELDS).writerow(row)
        check_losses(training_td, self.iteration)

    def on_evaluation_end(self, rollouts) -> None:
        now = time.monotonic()
        self.eval_s += now - self.last_time
        self.last_time = now
        self.eval_returns = [episode_return(r) for r in rollouts]


def run(args: BaselineArgs, run_dir: pathlib.Path) -> dict[str, Any]:
    """Train `args.algorithm` of BenchMARL on `args.scenario`; write the run directory; return the summary."""
    from benchmarl.experiment import Experiment
    from benchmarl.models import MlpConfig

    from marlcc.trainer import export
    from marlcc.trainer.ecosystem.benchmarl_task import FleetTask

    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "args.json").write_text(json.dumps(dataclasses.asdict(args), indent=2))
    task = FleetTask[args.scenario.upper()].get_task({"reward": args.reward_mode, "env_kwargs": args.env_kwargs})
    start = time.monotonic()
    progress = ProgressLog(run_dir / "progress.csv")
    experiment = Experiment(task=task, algorithm_config=algorithm_config(args.algorithm),
                            model_config=MlpConfig.get_from_yaml(), critic_model_config=MlpConfig.get_from_yaml(),
                            seed=args.seed, config=experiment_config(args, run_dir),
                            callbacks=[progress])
    experiment.run()
    wall = time.monotonic() - start
    actor = actor_of(experiment, args.algorithm)
    env = experiment.test_env
    path = export.export_actor(actor, run_dir / "policy.onnx", args.scenario, f"benchmarl_{args.algorithm}",
                               env.fleet.action_scale.tolist(),
                               training={"library": "benchmarl", **dataclasses.asdict(args)})
    summary = {"run": args.run_name, "frames": experiment.total_frames, "wall_s": round(wall, 1),
               "train_wall_s": progress.train_s,
               "frames_per_s": round(experiment.total_frames / max(progress.train_s, 1e-9), 1),
               "benchmarl_folder": str(experiment.folder_name),
               "benchmarl_eval_return": (sum(progress.eval_returns) / len(progress.eval_returns)
                                         if progress.eval_returns else None),
               "benchmarl_eval_episodes": len(progress.eval_returns),
               "policy": str(path)}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
