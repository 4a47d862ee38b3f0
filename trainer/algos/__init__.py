"""Learners on the batched simulator: one readable file per algorithm family."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from marlcc.trainer.algos import maddpg, ppo
    from marlcc.trainer.env_api import VecEnv


def make_learner(args: ppo.Args, env: VecEnv | None = None) -> ppo.Learner | maddpg.Learner:
    """The learner of `args.algorithm`: MADDPG's (`maddpg.py`) or the PPO family's (`ppo.py`)."""
    from marlcc.trainer.algos import maddpg, ppo

    if args.algorithm == "maddpg":
        return maddpg.Learner(args, env)
    return ppo.Learner(args, env)
