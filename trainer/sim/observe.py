"""The agents' observations (shared.observation.LAYOUT) from beliefs, readings and received messages.

Nothing here reads the true state: an ego knows its own belief (mean, covariance), its latest
sensor readings, and the neighbours' age-compensated belief messages. The builder is
`shared.scene.build` (the car calls the same one, batch 1): this module holds the simulator's
neighbour view of the held messages.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from marlcc.shared import scene
from marlcc.shared.estimation import NOISE, age_compensate, age_inflation_var
from marlcc.shared.sensors import MOUNT_NAMES
from marlcc.trainer.sim import comms
from marlcc.trainer.sim.core import RouteMap

FRONT, LEFT, RIGHT = (MOUNT_NAMES.index(n) for n in ("front", "left", "right"))
STALE_S = 0.5
"""A neighbour message older than this is ignored."""


@dataclass
class View:
    """What each ego knows of the other cars: [E, N_ego, N_other] (diagonal: not used)."""

    mean: torch.Tensor
    """[E, N, N, 5] age-compensated belief means (local s on the other's route)."""
    var: torch.Tensor
    """[E, N, N, 5] their variances, inflated by the age."""
    route: torch.Tensor
    """[E, N, N] long"""
    age: torch.Tensor
    """[E, N, N] s"""
    valid: torch.Tensor
    """[E, N, N] bool: a fresh message from a connected other car."""


def neighbour_view(held_msg: torch.Tensor, held_stamp: torch.Tensor, now_s: torch.Tensor,
                   compensate: bool) -> View:
    """The view from the held messages at time now_s [E]; `compensate=False` keeps them as received."""
    n = held_stamp.shape[-1]
    age = now_s[:, None, None] - held_stamp
    eye = torch.eye(n, dtype=torch.bool, device=age.device)
    valid = (held_stamp > -0.5 * comms.NEVER) & (age <= STALE_S) & ~eye
    age = torch.where(valid, age, torch.zeros_like(age))
    mean = held_msg[..., comms.MEAN]
    var = held_msg[..., comms.VAR]
    if compensate:
        mean = age_compensate(mean, age, held_msg[..., comms.ACCEL])
        var = var + age_inflation_var(age, NOISE)
    return View(mean, var, held_msg[..., comms.ROUTE].long(), age, valid)


def build(
    mean: torch.Tensor, std: torch.Tensor, route: torch.Tensor, ranges: torch.Tensor, wall_front: torch.Tensor,
    range_closing: torch.Tensor, view: View, nu_prev: torch.Tensor, target_speed: float, length_m: float,
    ref_offset_m: float, routes: RouteMap, table: torch.Tensor | None, zone_m: float, range_std_m: float,
) -> torch.Tensor:
    """[E, N, LAYOUT.size] observations (`shared.scene.build`, the builder the car runs).

    mean/std [E, N, 5] own belief; ranges [E, N, B] latest readings; wall_front [E, N] the front range
    the belief predicts from the walls alone; range_closing [E, N] the front range rate (m/s closing).
    """
    obs, _, _, _ = scene.build(mean, std, route, ranges[..., [FRONT, LEFT, RIGHT]], wall_front, range_closing,
                               view.mean, view.var, view.route, view.age, view.valid, nu_prev, target_speed,
                               length_m, ref_offset_m, routes, table, zone_m, range_std_m)
    return obs
