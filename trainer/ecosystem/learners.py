"""Which cars an outside learner controls, and the seed of one env copy (used by every wrapper of `FleetEnv`).

Human-driven (IDM) and scripted cars are part of the world but not of the learning problem: their actions are
ignored by `FleetEnv`. A scenario draws the same number of them in every episode (`Scenario.choose_humans`), so
an episode's learners fit a fixed number L of *learner slots*: slot k of env e is the k-th learning car (by car
index) of the episode running in env e. The mapping changes when the env starts a new episode.
"""

from __future__ import annotations

import numpy as np
import torch


def learner_slots(mask: torch.Tensor, count: int | None = None) -> torch.Tensor:
    """[E, L] long: the car indices of the learners of each env, in car order, from `learning_mask` [E, N].

    Raises ValueError when the envs do not all have `count` (default: env 0's count) learners."""
    per_env = mask.sum(-1)
    want = int(per_env[0]) if count is None else count
    if bool((per_env != want).any()):
        raise ValueError(f"every env must have the same number of learning cars (expected {want}, got "
                         f"{per_env.tolist()}); the scenario's human fraction must give a fixed count")
    if want < 1:
        raise ValueError("the scenario has no learning car (every car is human-driven or scripted)")
    order = torch.argsort((~mask).to(torch.int8), dim=-1, stable=True)  # learners first, in car order
    return order[:, :want]


def check_actions(action: torch.Tensor | np.ndarray) -> None:
    """Raise ValueError when an outside learner's action holds NaN or inf.

    The simulator would carry a NaN action into the car's state and from there into every observation and
    reward, silently; a learner that diverged must stop at the step it happened instead."""
    finite = torch.isfinite(action) if isinstance(action, torch.Tensor) else np.isfinite(np.asarray(action, float))
    if not bool(finite.all()):
        bad = int((~finite).sum())
        raise ValueError(f"{bad} of {finite.size if isinstance(finite, np.ndarray) else finite.numel()} action "
                         "values are NaN or inf: the learner diverged (or sent a malformed action)")


def copy_seed(seed: int | None) -> int:
    """The seed of one env copy: `seed` itself, or fresh OS entropy when None (gymnasium's convention), so
    copies built without a seed differ and copies built with seeds `base + index` are reproducible."""
    if seed is None:
        return int(np.random.SeedSequence().entropy % (2**31 - 1))
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative int or None, got {seed!r}")
    return int(seed)
