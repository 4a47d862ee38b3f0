"""What an ego knows of the scene, and the observation of `shared.observation.LAYOUT` built from it.

One implementation for the trainer (torch, egos [E, N], others [E, N, M]) and the car (numpy, one
ego [1], its fused neighbours [1, M]), array-module generic through `shared.xp.ops_for`: egos have
leading dims [...], the cars they know of [..., M], M >= 1 (the car pads "no neighbour" with one invalid row).
Nothing here reads the true state: an ego knows its own belief, its latest ranges and the other cars'
(age-compensated) beliefs; the simulator's truth goes through the same functions for its contact and
reward bookkeeping.

- Car ahead (`lane_leader`, `ahead_gap`): the nearest known car ahead in the ego's lane; the front
  ultrasonic range is fused with it (inverse variance) when it sees something closer than the wall the
  belief predicts and agrees with it within 3 sigma; a car seen only by the range finder (an unconnected
  human) gives the range as gap and the range rate as closing speed.
- Next conflict (`next_conflict`): the next crossing on the own route and the nearest other car heading
  to it on the crossing route; a car within `zone_m` past a point still occupies it (distance <= 0).
- Neighbour slots (`neighbour_slots`): the NEIGHBOUR_SLOTS nearest known cars (Euclidean), relative to
  the ego in its body frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from marlcc.shared import features, observation
from marlcc.shared.observation import LAYOUT, MAX_CONFLICT_DISTANCE_M, MAX_SENSED_RANGE_M, NEIGHBOUR_SLOTS
from marlcc.shared.sensors import ULTRASONIC_MAX_M
from marlcc.shared.track import Track, TrackArrays, curvature_at, to_world
from marlcc.shared.xp import ops_for

BIG_M = 1.0e6
"""Distance that stands for "none" (no car ahead, no conflict point, no partner)."""


class RouteAtlas:
    """Routes as one track atlas: route r occupies [offset[r], offset[r] + length_r) of `arrays`.

    Fields are arrays of one array module (torch in the trainer's `RouteMap`, numpy on the car):
    offset [R], lane [R] (integer: routes of one lane form one queue), lane_offset [R] (added to s to give
    the position along the lane), lap_m (the lap of one closed route, None for open routes).
    """

    arrays: TrackArrays
    offset: Any
    lane: Any
    lane_offset: Any
    lap_m: float | None

    def __init__(self, arrays: TrackArrays, offset: Any, lane: Any, lane_offset: Any, lap_m: float | None) -> None:
        self.arrays, self.offset, self.lane, self.lane_offset, self.lap_m = arrays, offset, lane, lane_offset, lap_m

    @classmethod
    def single(cls, track: Track) -> RouteAtlas:
        """The car's atlas: its one track as route 0 (numpy)."""
        return cls(track.arrays, np.zeros(1), np.zeros(1, dtype=np.int64), np.zeros(1),
                   track.length_m if track.closed else None)

    def pose(self, z: Any, route: Any) -> tuple[Any, Any, Any]:
        """World (x, y, heading) of the reference point of track-frame states z on their routes."""
        x, y, centre_heading = to_world(self.arrays, z[..., 0] + self.offset[route], z[..., 1])
        return x, y, centre_heading + z[..., 2]

    def curvature(self, s: Any, route: Any) -> Any:
        return curvature_at(self.arrays, s + self.offset[route])

    def lane_s(self, s: Any, route: Any) -> Any:
        return s + self.lane_offset[route]

    def wrap_delta(self, delta: Any) -> Any:
        """Along-lane differences wrapped into [0, lap) on a closed track; unchanged otherwise."""
        if self.lap_m is None:
            return delta
        return ops_for(delta).remainder(delta, self.lap_m)


def conflict_table(track: Track) -> np.ndarray | None:
    """[C, 4] (route, s, other_route, other_s) of a single closed track's crossings, both directions."""
    rows = [row for a, b in track.conflict_points for row in ((0.0, a, 0.0, b), (0.0, b, 0.0, a))]
    return np.asarray(rows, dtype=np.float64) if rows else None


def pick(values: Any, idx: Any) -> Any:
    """values [..., M] at idx [...] (one index per ego)."""
    return ops_for(values).take(values, idx[..., None])[..., 0]


def lane_leader(own_lane_s: Any, own_lane: Any, other_lane_s: Any, other_lane: Any, valid: Any,
                atlas: RouteAtlas) -> tuple[Any, Any, Any]:
    """(index [...], present [...] bool, centre distance along the lane [...]) of the car ahead in the lane.

    own_* [...]; other_* [..., M] as the ego sees them; valid [..., M]. The index is meaningless where
    nothing is present (distance BIG_M)."""
    xp = ops_for(other_lane_s)
    delta = atlas.wrap_delta(other_lane_s - own_lane_s[..., None])
    ok = valid & (other_lane == own_lane[..., None]) & (delta > 0.0)
    dist, idx = xp.min_index(xp.where(ok, delta, xp.full_like(delta, BIG_M)))
    return idx, dist < BIG_M, dist


def ahead_gap(own_speed: Any, own_var_s: Any, comm_present: Any, centre_m: Any, lead_speed: Any, lead_var_s: Any,
              front_m: Any, wall_front_m: Any, range_closing_mps: Any, length_m: float, range_std_m: float
              ) -> tuple[Any, Any, Any]:
    """(present bool, gap m, closing speed m/s) to the car ahead: messages fused with the front range."""
    xp = ops_for(front_m)
    zeros = xp.zeros_like(front_m)
    comm_gap = centre_m - length_m
    comm_var = lead_var_s + own_var_s
    sees = (front_m < ULTRASONIC_MAX_M) & (front_m < wall_front_m - 3.0 * range_std_m)
    agree = sees & comm_present & (xp.abs(front_m - comm_gap) < 3.0 * xp.sqrt(comm_var + range_std_m ** 2))
    w_range = 1.0 / range_std_m ** 2
    w_comm = 1.0 / xp.maximum(comm_var, 1e-6)
    fused = (w_range * front_m + w_comm * comm_gap) / (w_range + w_comm)
    gap = xp.where(agree, fused, xp.where(comm_present, comm_gap, xp.where(sees, front_m, zeros + MAX_SENSED_RANGE_M)))
    closing = xp.where(comm_present, own_speed - lead_speed, xp.where(sees, range_closing_mps, zeros))
    return comm_present | sees, gap, closing


def next_conflict(own_s: Any, own_route: Any, other_s: Any, other_route: Any, valid: Any, table: Any | None,
                  atlas: RouteAtlas, zone_m: float) -> tuple[Any, Any, Any, Any]:
    """(own distance [...] (BIG_M: none), partner index [...], partner present, partner distance along its route).

    table [C, 4] (route, s, other_route, other_s) holds both directions of every crossing, or None."""
    xp = ops_for(other_s)
    if table is None:
        big = xp.full_like(own_s, BIG_M)
        return big, xp.zeros_like(own_route), own_s > BIG_M, big
    c_route, c_s, c_other, c_other_s = table[:, 0], table[:, 1], table[:, 2], table[:, 3]
    dist = atlas.wrap_delta(c_s - own_s[..., None] + zone_m) - zone_m  # [..., C]
    dist = xp.where((own_route[..., None] == c_route) & (dist >= -zone_m), dist, xp.full_like(dist, BIG_M))
    own, which = xp.min_index(dist)
    cross_route, cross_s = c_other[which], c_other_s[which]
    d_other = atlas.wrap_delta(cross_s[..., None] - other_s + zone_m) - zone_m  # [..., M]
    ok = valid & (other_route == cross_route[..., None]) & (own < BIG_M)[..., None] & (d_other >= -zone_m)
    p_dist, partner = xp.min_index(xp.where(ok, d_other, xp.full_like(d_other, BIG_M)))
    return own, partner, p_dist < BIG_M, p_dist


def neighbour_slots(mean: Any, route: Any, other_mean: Any, other_route: Any, other_age: Any, valid: Any,
                    atlas: RouteAtlas, ref_offset_m: float) -> dict[str, Any]:
    """The NEIGHBOUR_SLOTS nearest known cars (Euclidean from the ego's reference point), in its body frame."""
    xp = ops_for(other_mean)
    x, y, heading = atlas.pose(mean, route)
    ox, oy, oh = atlas.pose(other_mean, other_route)  # [..., M]
    dx, dy = ox - x[..., None], oy - y[..., None]
    dist = xp.where(valid, xp.sqrt(dx * dx + dy * dy), xp.full_like(dx, 1e9))
    zero = xp.zeros_like(mean[..., 0])
    k = min(NEIGHBOUR_SLOTS, dist.shape[-1])
    d, idx = xp.smallest_k(dist, k)
    present = d < 1e8
    rel_x, rel_y = features.to_body_frame(xp.take(dx, idx), xp.take(dy, idx), heading[..., None])
    ovx, ovy = features.body_velocity_world(xp.take(oh, idx), xp.take(other_mean[..., 3], idx),
                                            xp.take(other_mean[..., 4], idx), ref_offset_m)
    evx, evy = features.body_velocity_world(heading, mean[..., 3], mean[..., 4], ref_offset_m)
    rvx, rvy = features.to_body_frame(ovx - evx[..., None], ovy - evy[..., None], heading[..., None])
    age = xp.take(other_age, idx)
    out = {}
    for name, val in (("present", xp.to_float(present)), ("rel_x", rel_x), ("rel_y", rel_y), ("rel_vx", rvx),
                      ("rel_vy", rvy), ("age", age)):
        val = xp.where(present, val, xp.zeros_like(val))  # an empty slot reads 0
        for slot in range(NEIGHBOUR_SLOTS):
            out[observation.neighbour_feature_name(slot, name)] = val[..., slot] if slot < k else zero
    return out


@dataclass(frozen=True)
class Scene:
    """What the observation is built from (arrays over the egos [...]; SI units)."""

    ahead_present: Any
    ahead_gap_m: Any
    ahead_closing_mps: Any
    conflict_m: Any
    """Own distance to the next conflict point (BIG_M: none)."""
    partner_present: Any
    partner_m: Any
    partner_speed_mps: Any


def observation_values(mean: Any, std: Any, ranges: Any, scene: Scene, curvature_here: Any, curvature_ahead: Any,
                       target_speed_mps: Any, nu_prev: Any, slots: dict[str, Any]) -> dict[str, Any]:
    """Every feature of LAYOUT (SI units) for egos [...]: mean/std [..., 5], ranges [..., 3] (front, left,
    right; max range on dropout), nu_prev [..., 2], slots from `neighbour_slots`."""
    xp = ops_for(mean)
    zeros = xp.zeros_like(mean[..., 0])
    has_conflict = scene.conflict_m < MAX_CONFLICT_DISTANCE_M
    with_partner = has_conflict & scene.partner_present
    values = {
        "own_speed": mean[..., 3],
        "own_yaw_rate": mean[..., 4],
        "own_lateral_offset": mean[..., 1],
        "own_heading_error": mean[..., 2],
        "own_std_along": std[..., 0],
        "own_std_lateral": std[..., 1],
        "own_std_heading": std[..., 2],
        "own_std_speed": std[..., 3],
        "target_speed": zeros + target_speed_mps,
        "ahead_present": xp.to_float(scene.ahead_present),
        "ahead_gap": scene.ahead_gap_m,
        "ahead_closing_speed": scene.ahead_closing_mps,
        "range_front": ranges[..., 0],
        "range_left": ranges[..., 1],
        "range_right": ranges[..., 2],
        "curvature_here": curvature_here,
        "curvature_ahead": curvature_ahead,
        "conflict_distance": xp.minimum(scene.conflict_m, MAX_CONFLICT_DISTANCE_M),
        "conflict_other_distance": xp.where(with_partner, xp.minimum(scene.partner_m, MAX_CONFLICT_DISTANCE_M),
                                            zeros + MAX_CONFLICT_DISTANCE_M),
        "conflict_other_speed": xp.where(with_partner, scene.partner_speed_mps, zeros),
        "prev_accel_along": nu_prev[..., 0],
        "prev_accel_lateral": nu_prev[..., 1],
    }
    values.update(slots)
    return values


def build(mean: Any, std: Any, route: Any, ranges: Any, wall_front_m: Any, range_closing_mps: Any,
          other_mean: Any, other_var: Any, other_route: Any, other_age: Any, valid: Any, nu_prev: Any,
          target_speed_mps: Any, length_m: float, ref_offset_m: float, atlas: RouteAtlas, table: Any | None,
          zone_m: float, range_std_m: float) -> tuple[Any, Scene, Any, Any]:
    """The encoded observation [..., LAYOUT.size], the Scene, and the indices of the car ahead and of the
    conflict partner among the others [...] (meaningful where present).

    mean/std [..., 5] own belief; ranges [..., 3] (front, left, right); wall_front_m [...] the front range the
    belief predicts from the walls alone; range_closing_mps [...] the front range rate; other_* [..., M, 5] /
    [..., M] the others' age-compensated beliefs (variances inflated), routes, message ages, validity.
    """
    s, v = mean[..., 0], mean[..., 3]
    lane_s, lane = atlas.lane_s(s, route), atlas.lane[route]
    lead, comm_present, centre = lane_leader(lane_s, lane, atlas.lane_s(other_mean[..., 0], other_route),
                                             atlas.lane[other_route], valid, atlas)
    present, gap, closing = ahead_gap(v, std[..., 0] ** 2, comm_present, centre, pick(other_mean[..., 3], lead),
                                      pick(other_var[..., 0], lead), ranges[..., 0], wall_front_m,
                                      range_closing_mps, length_m, range_std_m)
    own_c, partner, p_present, p_dist = next_conflict(s, route, other_mean[..., 0], other_route, valid, table,
                                                      atlas, zone_m)
    scene = Scene(present, gap, closing, own_c, p_present, p_dist, pick(other_mean[..., 3], partner))
    slots = neighbour_slots(mean, route, other_mean, other_route, other_age, valid, atlas, ref_offset_m)
    values = observation_values(mean, std, ranges, scene, atlas.curvature(s, route),
                                atlas.curvature(s + observation.CURVATURE_PREVIEW_M, route), target_speed_mps,
                                nu_prev, slots)
    return LAYOUT.encode(values), scene, lead, partner
