"""The agents' observations (shared.observation.LAYOUT) from beliefs, readings and received messages.

Nothing here reads the true state: an ego knows its own belief (mean, covariance), its latest
sensor readings, and the neighbours' age-compensated belief messages. The per-pair maths is in
`shared.features` (the car calls the same functions).

Car ahead: the nearest known car ahead in the lane from the messages; the front ultrasonic range
is fused with it (inverse-variance) when it sees something closer than the wall the belief
predicts and agrees with it within 3 sigma; a car seen only by the range finder (an unconnected
human) gives the range as gap and the range rate as closing speed.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from marlcc.shared import features, observation
from marlcc.shared.estimation import NOISE, age_compensate
from marlcc.shared.observation import LAYOUT, MAX_CONFLICT_DISTANCE_M, MAX_SENSED_RANGE_M, NEIGHBOUR_SLOTS
from marlcc.shared.sensors import MOUNT_NAMES, ULTRASONIC_MAX_M
from marlcc.trainer.sim import comms
from marlcc.trainer.sim.core import RouteMap, conflicts, leaders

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
        rate = torch.tensor([s * s for s in NOISE.process_std], device=age.device)
        var = var + rate * age.unsqueeze(-1)
    return View(mean, var, held_msg[..., comms.ROUTE].long(), age, valid)


def build(
    mean: torch.Tensor, std: torch.Tensor, route: torch.Tensor, ranges: torch.Tensor, wall_front: torch.Tensor,
    range_closing: torch.Tensor, view: View, nu_prev: torch.Tensor, target_speed: float, length_m: float,
    ref_offset_m: float, routes: RouteMap, table: torch.Tensor | None, zone_m: float, range_std_m: float,
) -> torch.Tensor:
    """[E, N, LAYOUT.size] observations.

    mean/std [E, N, 5] own belief; ranges [E, N, B] latest readings; wall_front [E, N] the front range
    the belief predicts from the walls alone; range_closing [E, N] the front range rate (m/s closing).
    """
    e, n = route.shape
    zeros = torch.zeros_like(mean[..., 0])
    s, v = mean[..., 0], mean[..., 3]
    lane_s, lane = routes.lane_s(s, route), routes.lane[route]
    other_lane_s = routes.lane_s(view.mean[..., 0], view.route)
    lead, comm_present, centre = leaders(lane_s, lane, other_lane_s, routes.lane[view.route], view.valid, routes)
    pick = lead.unsqueeze(-1)
    lead_v = view.mean[..., 3].gather(-1, pick).squeeze(-1)
    lead_var_s = view.var[..., 0].gather(-1, pick).squeeze(-1)
    comm_gap = centre - length_m
    comm_var = lead_var_s + std[..., 0] ** 2
    front = ranges[..., FRONT]
    sees = (front < ULTRASONIC_MAX_M) & (front < wall_front - 3.0 * range_std_m)
    agree = sees & comm_present & ((front - comm_gap).abs() < 3.0 * torch.sqrt(comm_var + range_std_m ** 2))
    w_range = 1.0 / range_std_m ** 2
    w_comm = 1.0 / comm_var.clamp(min=1e-6)
    fused = (w_range * front + w_comm * comm_gap) / (w_range + w_comm)
    gap = torch.where(agree, fused,
                      torch.where(comm_present, comm_gap, torch.where(sees, front, zeros + MAX_SENSED_RANGE_M)))
    closing = torch.where(comm_present, v - lead_v, torch.where(sees, range_closing, zeros))
    present = comm_present | sees

    own_c, partner, p_present, p_dist = conflicts(s, route, view.mean[..., 0], view.route, view.valid, table,
                                                  routes, zone_m)
    p_speed = view.mean[..., 3].gather(-1, partner.unsqueeze(-1)).squeeze(-1)
    has_conflict = own_c < MAX_CONFLICT_DISTANCE_M
    values = {
        "own_speed": v,
        "own_yaw_rate": mean[..., 4],
        "own_lateral_offset": mean[..., 1],
        "own_heading_error": mean[..., 2],
        "own_std_along": std[..., 0],
        "own_std_lateral": std[..., 1],
        "own_std_heading": std[..., 2],
        "own_std_speed": std[..., 3],
        "target_speed": zeros + target_speed,
        "ahead_present": present.float(),
        "ahead_gap": gap,
        "ahead_closing_speed": closing,
        "range_front": front,
        "range_left": ranges[..., LEFT],
        "range_right": ranges[..., RIGHT],
        "curvature_here": routes.curvature(s, route),
        "curvature_ahead": routes.curvature(s + observation.CURVATURE_PREVIEW_M, route),
        "conflict_distance": own_c.clamp(max=MAX_CONFLICT_DISTANCE_M),
        "conflict_other_distance": torch.where(has_conflict & p_present, p_dist.clamp(max=MAX_CONFLICT_DISTANCE_M),
                                               zeros + MAX_CONFLICT_DISTANCE_M),
        "conflict_other_speed": torch.where(has_conflict & p_present, p_speed, zeros),
        "prev_accel_along": nu_prev[..., 0],
        "prev_accel_lateral": nu_prev[..., 1],
    }
    values.update(neighbour_slots(mean, route, view, routes, ref_offset_m))
    return LAYOUT.encode(values)


def neighbour_slots(mean: torch.Tensor, route: torch.Tensor, view: View, routes: RouteMap,
                    ref_offset_m: float) -> dict[str, torch.Tensor]:
    """The NEIGHBOUR_SLOTS nearest known cars, relative to the ego in its body frame."""
    x, y, heading = routes.pose(mean, route)
    ox, oy, oh = routes.pose(view.mean, view.route)  # [E, N, N]
    dx, dy = ox - x.unsqueeze(-1), oy - y.unsqueeze(-1)
    dist = torch.where(view.valid, torch.sqrt(dx * dx + dy * dy), torch.full_like(dx, 1e9))
    k = min(NEIGHBOUR_SLOTS, dist.shape[-1])
    d, idx = torch.topk(dist, k, dim=-1, largest=False)
    present = d < 1e8
    rel_x, rel_y = features.to_body_frame(dx.gather(-1, idx), dy.gather(-1, idx), heading.unsqueeze(-1))
    ovx, ovy = features.body_velocity_world(oh.gather(-1, idx), view.mean[..., 3].gather(-1, idx),
                                            view.mean[..., 4].gather(-1, idx), ref_offset_m)
    evx, evy = features.body_velocity_world(heading, mean[..., 3], mean[..., 4], ref_offset_m)
    rvx, rvy = features.to_body_frame(ovx - evx.unsqueeze(-1), ovy - evy.unsqueeze(-1), heading.unsqueeze(-1))
    age = view.age.gather(-1, idx)
    out = {}
    zero = torch.zeros_like(mean[..., 0])
    for slot in range(NEIGHBOUR_SLOTS):
        for name, val in (("present", present.float()), ("rel_x", rel_x), ("rel_y", rel_y), ("rel_vx", rvx),
                          ("rel_vy", rvy), ("age", age)):
            value = torch.where(present[..., slot], val[..., slot], zero) if slot < k else zero
            out[observation.neighbour_feature_name(slot, name)] = value
    return out
