"""What the car knows about its surroundings, and the policy's observation built from it.

Pure functions over the car's belief, its latest ranges and its neighbours' fused beliefs, in the
track frame of one path (every car of the testbed drives the same path). The observation is
`shared.observation.LAYOUT.encode` of these values; when the trainer's array-generic feature helpers
land in `shared/`, `observation_values` should call them instead (one definition of each feature).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from marlcc.shared import estimation, observation
from marlcc.shared.model import VehicleParams
from marlcc.shared.observation import LAYOUT, MAX_CONFLICT_DISTANCE_M, MAX_SENSED_RANGE_M, NEIGHBOUR_SLOTS
from marlcc.shared.track import Track
from marlcc.vehicle.peers import FusedNeighbour


@dataclass(frozen=True)
class Ahead:
    """The nearest neighbour ahead on the own path (bumper to bumper)."""

    car_id: int
    gap_m: float
    closing_speed_mps: float
    """Own speed minus its speed (> 0: closing in)."""
    speed_mps: float
    accel_mps2: float
    """Its intended along-track acceleration."""
    s_m: float
    var_s_m2: float


@dataclass(frozen=True)
class Conflict:
    """The next conflict point (crossing) ahead on the own path, and the nearest other car heading to it."""

    distance_m: float
    """Along-path distance from own position to the point (MAX_CONFLICT_DISTANCE_M if none)."""
    other_distance_m: float
    """Along-path distance of the nearest other car to its pass of the point (capped likewise)."""
    other_speed_mps: float
    other_id: int | None


def ahead_along(s: float, other_s: float, lap_m: float | None) -> float:
    """Along-path distance from s forward to other_s (modulo the lap on a closed track)."""
    ds = other_s - s
    return ds % lap_m if lap_m is not None else ds


def find_ahead(own: np.ndarray, neighbours: list[FusedNeighbour], track: Track, p: VehicleParams,
               max_gap_m: float = MAX_SENSED_RANGE_M) -> Ahead | None:
    lap = track.length_m if track.closed else None
    best = None
    for n in neighbours:
        gap = ahead_along(own[0], n.mean[0], lap) - p.length_m
        if -p.length_m < gap <= max_gap_m and (best is None or gap < best.gap_m):
            best = Ahead(n.car_id, gap, own[3] - n.mean[3], n.mean[3], n.accel_along_mps2, n.mean[0],
                         float(n.cov[0, 0]))
    return best


def next_conflict(own: np.ndarray, neighbours: list[FusedNeighbour], track: Track) -> Conflict:
    """The crossing ahead, and who else approaches it along the other pass (first come, first served)."""
    lap = track.length_m if track.closed else None
    none = Conflict(MAX_CONFLICT_DISTANCE_M, MAX_CONFLICT_DISTANCE_M, 0.0, None)
    best = none
    for s_a, s_b in track.conflict_points:
        for mine, other in ((s_a, s_b), (s_b, s_a)):
            dist = ahead_along(own[0], mine, lap)
            if dist >= min(best.distance_m, MAX_CONFLICT_DISTANCE_M):
                continue
            other_dist, other_speed, other_id = MAX_CONFLICT_DISTANCE_M, 0.0, None
            for n in neighbours:
                d_n = ahead_along(n.mean[0], other, lap)
                # The same car cannot be on both passes: one that is nearer to our pass than to the other
                # is on our branch (ahead of or behind us), not crossing it.
                if d_n < other_dist and d_n < ahead_along(n.mean[0], mine, lap):
                    other_dist, other_speed, other_id = d_n, float(n.mean[3]), n.car_id
            best = Conflict(dist, other_dist, other_speed, other_id)
    return best


def body_velocity(mean: np.ndarray, heading: float, p: VehicleParams) -> np.ndarray:
    """World velocity of the reference point of a belief mean with world heading `heading`."""
    v, r = mean[3], mean[4]
    c, s = math.cos(heading), math.sin(heading)
    ell = p.ref_offset_m
    return np.array([v * c - ell * r * s, v * s + ell * r * c])


def observation_values(
    own_mean: np.ndarray, own_cov: np.ndarray, ranges_m: dict[str, float], neighbours: list[FusedNeighbour],
    track: Track, p: VehicleParams, target_speed_mps: float, prev_virtual: np.ndarray,
) -> dict[str, float]:
    """Every feature of LAYOUT, in SI units (LAYOUT.encode scales them)."""
    std = np.sqrt(np.maximum(np.diag(own_cov), 0.0))
    ahead = find_ahead(own_mean, neighbours, track, p)
    conflict = next_conflict(own_mean, neighbours, track)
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
        "ahead_present": 1.0 if ahead else 0.0,
        "ahead_gap": ahead.gap_m if ahead else MAX_SENSED_RANGE_M,
        "ahead_closing_speed": ahead.closing_speed_mps if ahead else 0.0,
        "range_front": ranges_m.get("front", MAX_SENSED_RANGE_M),
        "range_left": ranges_m.get("left", MAX_SENSED_RANGE_M),
        "range_right": ranges_m.get("right", MAX_SENSED_RANGE_M),
        "curvature_here": float(track.curvature_at(own_mean[0])),
        "curvature_ahead": float(track.curvature_at(own_mean[0] + observation.CURVATURE_PREVIEW_M)),
        "conflict_distance": min(conflict.distance_m, MAX_CONFLICT_DISTANCE_M),
        "conflict_other_distance": min(conflict.other_distance_m, MAX_CONFLICT_DISTANCE_M),
        "conflict_other_speed": conflict.other_speed_mps,
        "prev_accel_along": prev_virtual[0],
        "prev_accel_lateral": prev_virtual[1],
    }
    x, y, heading = (float(a) for a in estimation.world_pose(own_mean, track.arrays))
    c, s = math.cos(heading), math.sin(heading)
    own_vel = body_velocity(own_mean, heading, p)
    slots = []
    for n in neighbours:
        nx, ny, nh = (float(a) for a in estimation.world_pose(n.mean, track.arrays))
        dx, dy = nx - x, ny - y
        dv = body_velocity(n.mean, nh, p) - own_vel
        slots.append((math.hypot(dx, dy), c * dx + s * dy, -s * dx + c * dy, c * dv[0] + s * dv[1],
                      -s * dv[0] + c * dv[1], n.age_s))
    slots.sort(key=lambda row: row[0])
    for k in range(NEIGHBOUR_SLOTS):
        row = slots[k] if k < len(slots) else None
        for q, value in zip(("present", "rel_x", "rel_y", "rel_vx", "rel_vy", "age"),
                            (1.0, *row[1:]) if row else (0.0,) * 6, strict=True):
            values[observation.neighbour_feature_name(k, q)] = value
    return {k: float(v) for k, v in values.items()}


def build_observation(*args, **kwargs) -> np.ndarray:
    """LAYOUT-encoded observation [LAYOUT.size] float32 (arguments as `observation_values`)."""
    return np.asarray(LAYOUT.encode({k: np.float64(v) for k, v in observation_values(*args, **kwargs).items()}),
                      dtype=np.float32)
