"""What the car knows about its surroundings, and the policy's observation built from it.

The car's single-ego, numpy counterpart of the trainer's `trainer/sim/observe.py`, so the policy sees
on the car what it saw in training: the per-pair maths is `shared.features` (array-generic); the
selection logic (car ahead, conflict partner, range/message fusion of the gap) mirrors observe.py and
trainer/sim/core.py line by line, on the car's fused neighbour beliefs instead of the simulator's
held messages. Every car of the testbed drives one closed path (path_id 0).

Car ahead: the nearest car ahead on the path from the neighbours' (age-compensated) beliefs; the
front ultrasonic range is fused with it (inverse variance) when it sees something closer than the
wall the belief predicts and agrees with it within 3 sigma; a car seen only by the range finder gives
the range as gap and the range rate as closing speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from marlcc.shared import estimation, observation
from marlcc.shared import features as shared_features
from marlcc.shared.model import VehicleParams
from marlcc.shared.observation import LAYOUT, MAX_CONFLICT_DISTANCE_M, MAX_SENSED_RANGE_M, NEIGHBOUR_SLOTS
from marlcc.shared.sensors import ULTRASONIC_MAX_M
from marlcc.shared.track import Track
from marlcc.vehicle.peers import FusedNeighbour


@dataclass(frozen=True)
class Ahead:
    """The car ahead on the own path, as the observation and the controllers use it."""

    present: bool
    gap_m: float
    """Bumper to bumper (MAX_SENSED_RANGE_M when nothing is ahead)."""
    closing_speed_mps: float
    """Own speed minus its speed (> 0: closing in)."""
    car_id: int | None = None
    """The connected car it is (None: seen by the range finder only, or nothing)."""
    s_m: float = 0.0
    """Its believed along-track position (connected cars)."""
    var_s_m2: float = 0.0
    speed_mps: float = 0.0
    accel_mps2: float = 0.0
    """Its intended along-track acceleration (from its message)."""


NOTHING_AHEAD = Ahead(False, MAX_SENSED_RANGE_M, 0.0)


@dataclass(frozen=True)
class Conflict:
    """The next conflict point (crossing) on the own path, and the nearest other car heading to it."""

    distance_m: float
    """Along-path distance to the point (<= 0 while within `zone_m` past it; BIG if none)."""
    other_present: bool
    other_distance_m: float
    """Along-path distance of that car to its pass of the point."""
    other_speed_mps: float
    other_id: int | None


BIG_M = 1e6


def ahead_along(s: float, other_s: float, lap_m: float | None) -> float:
    """Along-path distance from s forward to other_s ([0, lap) on a closed track)."""
    ds = other_s - s
    return ds % lap_m if lap_m is not None else ds


def leader(own_s: float, neighbours: list[FusedNeighbour], lap_m: float | None) -> tuple[FusedNeighbour | None, float]:
    """The nearest neighbour ahead on the path and its centre distance (trainer/sim/core.leaders)."""
    best, dist = None, BIG_M
    for n in neighbours:
        delta = ahead_along(own_s, float(n.mean[0]), lap_m)
        if 0.0 < delta < dist:
            best, dist = n, delta
    return best, dist


def find_ahead(own_mean: np.ndarray, own_var_s: float, neighbours: list[FusedNeighbour], track: Track,
               p: VehicleParams, front_range_m: float | None = None, wall_front_m: float | None = None,
               range_closing_mps: float = 0.0, range_std_m: float = estimation.NOISE.range_std_m) -> Ahead:
    """The car ahead from the beliefs, fused with the front range as trainer/sim/observe.build does."""
    lap = track.length_m if track.closed else None
    lead, centre = leader(float(own_mean[0]), neighbours, lap)
    v = float(own_mean[3])
    front = ULTRASONIC_MAX_M if front_range_m is None else front_range_m
    wall = ULTRASONIC_MAX_M if wall_front_m is None else wall_front_m
    sees = front < ULTRASONIC_MAX_M and front < wall - 3.0 * range_std_m
    if lead is None:
        return Ahead(True, front, range_closing_mps) if sees else NOTHING_AHEAD
    comm_gap = centre - p.length_m
    lead_var_s = float(lead.cov[0, 0])
    comm_var = lead_var_s + own_var_s
    gap = comm_gap
    if sees and abs(front - comm_gap) < 3.0 * math.sqrt(comm_var + range_std_m**2):
        w_range, w_comm = 1.0 / range_std_m**2, 1.0 / max(comm_var, 1e-6)
        gap = (w_range * front + w_comm * comm_gap) / (w_range + w_comm)
    return Ahead(True, gap, v - float(lead.mean[3]), lead.car_id, float(lead.mean[0]), lead_var_s,
                 float(lead.mean[3]), lead.accel_along_mps2)


def next_conflict(own_s: float, neighbours: list[FusedNeighbour], track: Track, zone_m: float) -> Conflict:
    """Next conflict point and its partner (trainer/sim/core.conflicts): a car within zone_m past a
    point counts as at it (distance <= 0)."""
    lap = track.length_m if track.closed else None
    best: tuple[float, float] | None = None
    for s_a, s_b in track.conflict_points:
        for mine, other in ((s_a, s_b), (s_b, s_a)):
            dist = ahead_along(own_s - zone_m, mine, lap) - zone_m
            if best is None or dist < best[0]:
                best = (dist, other)
    if best is None:
        return Conflict(BIG_M, False, BIG_M, 0.0, None)
    own_dist, cross_s = best
    partner, p_dist = None, BIG_M
    for n in neighbours:
        d = ahead_along(float(n.mean[0]) - zone_m, cross_s, lap) - zone_m
        if d < p_dist:
            partner, p_dist = n, d
    if partner is None:
        return Conflict(own_dist, False, BIG_M, 0.0, None)
    return Conflict(own_dist, True, p_dist, float(partner.mean[3]), partner.car_id)


def observation_values(
    own_mean: np.ndarray, own_cov: np.ndarray, ranges_m: dict[str, float], ahead: Ahead, conflict: Conflict,
    neighbours: list[FusedNeighbour], track: Track, p: VehicleParams, target_speed_mps: float,
    prev_virtual: np.ndarray,
) -> dict[str, float]:
    """Every feature of LAYOUT, in SI units (LAYOUT.encode scales them)."""
    std = np.sqrt(np.maximum(np.diag(own_cov), 0.0))
    has_conflict = conflict.distance_m < MAX_CONFLICT_DISTANCE_M
    with_partner = has_conflict and conflict.other_present
    values: dict[str, float] = {
        "own_speed": own_mean[3],
        "own_yaw_rate": own_mean[4],
        "own_lateral_offset": own_mean[1],
        "own_heading_error": own_mean[2],
        "own_std_along": std[0],
        "own_std_lateral": std[1],
        "own_std_heading": std[2],
        "own_std_speed": std[3],
        "target_speed": target_speed_mps,
        "ahead_present": 1.0 if ahead.present else 0.0,
        "ahead_gap": ahead.gap_m,
        "ahead_closing_speed": ahead.closing_speed_mps,
        "range_front": ranges_m.get("front", MAX_SENSED_RANGE_M),
        "range_left": ranges_m.get("left", MAX_SENSED_RANGE_M),
        "range_right": ranges_m.get("right", MAX_SENSED_RANGE_M),
        "curvature_here": float(track.curvature_at(own_mean[0])),
        "curvature_ahead": float(track.curvature_at(own_mean[0] + observation.CURVATURE_PREVIEW_M)),
        "conflict_distance": min(conflict.distance_m, MAX_CONFLICT_DISTANCE_M),
        "conflict_other_distance": min(conflict.other_distance_m, MAX_CONFLICT_DISTANCE_M) if with_partner
        else MAX_CONFLICT_DISTANCE_M,
        "conflict_other_speed": conflict.other_speed_mps if with_partner else 0.0,
        "prev_accel_along": prev_virtual[0],
        "prev_accel_lateral": prev_virtual[1],
    }
    values.update(neighbour_slots(own_mean, neighbours, track, p))
    return {k: float(v) for k, v in values.items()}


def neighbour_slots(own_mean: np.ndarray, neighbours: list[FusedNeighbour], track: Track,
                    p: VehicleParams) -> dict[str, float]:
    """The NEIGHBOUR_SLOTS nearest known cars (Euclidean), relative to the ego in its body frame."""
    x, y, heading = estimation.world_pose(own_mean, track.arrays)
    evx, evy = shared_features.body_velocity_world(heading, own_mean[3], own_mean[4], p.ref_offset_m)
    rows = []
    if neighbours:
        means = np.stack([n.mean for n in neighbours])
        ox, oy, oh = estimation.world_pose(means, track.arrays)
        dx, dy = ox - x, oy - y
        rel_x, rel_y = shared_features.to_body_frame(dx, dy, heading)
        ovx, ovy = shared_features.body_velocity_world(oh, means[:, 3], means[:, 4], p.ref_offset_m)
        rvx, rvy = shared_features.to_body_frame(ovx - evx, ovy - evy, heading)
        dist = np.hypot(dx, dy)
        rows = sorted(zip(dist, rel_x, rel_y, rvx, rvy, [n.age_s for n in neighbours], strict=True),
                      key=lambda row: row[0])
    out = {}
    for k in range(NEIGHBOUR_SLOTS):
        row = (1.0, *rows[k][1:]) if k < len(rows) else (0.0,) * 6
        for q, value in zip(("present", "rel_x", "rel_y", "rel_vx", "rel_vy", "age"), row, strict=True):
            out[observation.neighbour_feature_name(k, q)] = value
    return out


def encode(values: dict[str, float]) -> np.ndarray:
    """LAYOUT-encoded observation [LAYOUT.size] float32."""
    return np.asarray(LAYOUT.encode({k: np.float64(v) for k, v in values.items()}), dtype=np.float32)
