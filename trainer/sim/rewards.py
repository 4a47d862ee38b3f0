"""Per-agent and team rewards of one step, from the true states before and after it.

Written over an optional coalition dimension: z_next may be [E, N, 5] (the real step) or
[E, C, N, 5] (counterfactual coalitions); the `Context` (who is ahead, who is near) comes from the
state before the step and is the same for all, so the full coalition reproduces the real step exactly.

    r_i = - w_track ((v - v_target) / v_target)^2
          - w_space (spacing error / (standstill + h v_target))^2       (two-sided, or only when too close)
          - w_jerk (jerk / jerk_scale)^2
          - w_fuel rho(v, a)                                              (shared.features.fuel_rate)
          - w_safe J_safe                                                 (headway + crossing proximity)
          - w_collision [collided]
          + w_progress ds / (v_target dt)
    team reward = mean_i r_i

The jerk and fuel terms are the car's private costs (`events["private"]`, >= 0): they depend on its
own action alone, so MARL-CC pays them to the car directly instead of through the coalition game.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from marlcc.shared import features
from marlcc.trainer.sim.core import Context, RouteMap, gather_agents


@dataclass(frozen=True)
class RewardWeights:
    track: float = 1.0
    """Speed tracking error to the target speed."""
    space: float = 0.5
    """Spacing error to the constant time-headway policy."""
    two_sided_spacing: bool = False
    """Penalize gaps larger than the policy too (platoons); else only gaps below it."""
    follow_range_headways: float = 3.0
    """Spacing is only scored while the gap is below this many desired gaps."""
    jerk: float = 0.02
    fuel: float = 0.1
    safe: float = 1.0
    min_time_headway_s: float = 0.3
    """J_safe: the headway term starts below standstill + this * v."""
    collision: float = 10.0
    progress: float = 0.5


@dataclass(frozen=True)
class RewardConsts:
    """Scenario constants the reward needs (built by the env from the scenario)."""

    dt_s: float
    target_speed_mps: float
    standstill_m: float
    time_headway_s: float
    length_m: float
    width_m: float
    jerk_scale_mps3: float
    proximity_m: float


def car_contacts(x, y, heading, near_x, near_y, near_heading, length: float, width: float):
    """Footprint contact of each car with each of its near cars, two discs per car: [..., K] bool."""
    offset = 0.5 * (length - width)
    radius = 0.5 * width
    hits = None
    for a in (-offset, offset):
        ax, ay = (x + a * torch.cos(heading)).unsqueeze(-1), (y + a * torch.sin(heading)).unsqueeze(-1)
        for b in (-offset, offset):
            bx, by = near_x + b * torch.cos(near_heading), near_y + b * torch.sin(near_heading)
            hit = (ax - bx) ** 2 + (ay - by) ** 2 < (2.0 * radius) ** 2
            hits = hit if hits is None else hits | hit
    return hits


def step_rewards(z_prev: torch.Tensor, z_next: torch.Tensor, accel_prev: torch.Tensor, route: torch.Tensor,
                 ctx: Context, routes: RouteMap, c: RewardConsts, w: RewardWeights,
                 pose: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None):
    """(reward [..., N], events) for z_next [..., N, 5]; events: accel, collided [..., N] bool, private (jerk +
    fuel cost, included in the reward), terms (name -> its signed, weighted share of the reward; they sum to it).

    `pose`: the world (x, y, heading) of z_next if the caller has it (coalitions select it per agent).
    """
    if z_next.dim() == 4:  # coalition dimension: [E, C, N, 5]; per-env inputs broadcast over C
        z_prev, accel_prev = z_prev.unsqueeze(1), accel_prev.unsqueeze(1)
        route = route.unsqueeze(1).expand(z_next.shape[:-1])
        leader_present, partner_present = ctx.leader_present.unsqueeze(1), ctx.partner_present.unsqueeze(1)
    else:
        leader_present, partner_present = ctx.leader_present, ctx.partner_present
    v_prev, v = z_prev[..., 3], z_next[..., 3]
    accel = (v - v_prev) / c.dt_s
    jerk = (accel - accel_prev) / c.dt_s
    s_next = z_next[..., 0]
    ds = s_next - z_prev[..., 0]
    if routes.lap_m is not None:
        ds = torch.remainder(ds + 0.5 * routes.lap_m, routes.lap_m) - 0.5 * routes.lap_m

    lane_s = routes.lane_s(s_next, route)
    gap = routes.wrap_delta(gather_agents(lane_s, ctx.leader) - lane_s) - c.length_m
    present = leader_present.expand_as(gap)
    desired = c.standstill_m + c.time_headway_s * v
    err = features.spacing_error(gap, v, c.standstill_m, c.time_headway_s)
    scale = c.standstill_m + c.time_headway_s * c.target_speed_mps
    followed = present & (gap < w.follow_range_headways * desired)
    err = err if w.two_sided_spacing else torch.clamp(err, max=0.0)
    spacing = torch.where(followed, (err / scale).clamp(-3.0, 3.0) ** 2, torch.zeros_like(err))

    x, y, heading = routes.pose(z_next, route) if pose is None else pose
    nx, ny, nh = (gather_agents(t, ctx.near) for t in (x, y, heading))
    contact = car_contacts(x, y, heading, nx, ny, nh, c.length_m, c.width_m).any(dim=-1)
    wall = z_next[..., 1].abs() + 0.5 * c.width_m > routes.half_width[route]
    collided = contact | wall

    safe = features.safety_penalty(gap, v, present.float(), c.standstill_m, w.min_time_headway_s)
    px, py = gather_agents(x, ctx.partner), gather_agents(y, ctx.partner)
    partner_dist = torch.sqrt((x - px) ** 2 + (y - py) ** 2)
    crossing = torch.where(partner_present, features.proximity_penalty(partner_dist, c.proximity_m),
                           torch.zeros_like(partner_dist))
    j_safe = safe + crossing

    terms = {
        "track": -w.track * ((v - c.target_speed_mps) / c.target_speed_mps) ** 2,
        "spacing": -w.space * spacing,
        "jerk": -w.jerk * (jerk / c.jerk_scale_mps3) ** 2,
        "fuel": -w.fuel * features.fuel_rate(v, accel, c.target_speed_mps),
        "headway": -w.safe * safe,
        "crossing": -w.safe * crossing,
        "collision": -w.collision * collided.float(),
        "progress": w.progress * ds / (c.target_speed_mps * c.dt_s),
    }
    reward = sum(terms.values())
    private = -(terms["jerk"] + terms["fuel"])
    events = {"accel": accel, "collided": collided, "car_contact": contact, "wall_contact": wall, "private": private,
              "j_safe": j_safe, "gap": gap, "terms": terms,
              "spacing_error": features.spacing_error(gap, v, c.standstill_m, c.time_headway_s)}
    return reward, events
