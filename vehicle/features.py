"""What the car knows about its surroundings, and the policy's observation built from it.

Thin adapters from the car's fused neighbour beliefs (`vehicle.peers.FusedNeighbour`) to the one
implementation the trainer runs batched, `shared.scene` (car ahead, next conflict and its partner,
neighbour slots, the observation), here with batch 1, so the policy sees on the car what it saw in
training (`tests/test_parity.py` holds the two paths together). Every car of the testbed drives one
closed path (path_id 0).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from marlcc.shared import estimation, observation, scene
from marlcc.shared.model import VehicleParams
from marlcc.shared.observation import LAYOUT, MAX_SENSED_RANGE_M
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


@functools.lru_cache(maxsize=8)
def _atlas(track: Track) -> tuple[scene.RouteAtlas, np.ndarray | None]:
    """The car's route atlas (its one path as route 0) and crossing table, built once per map."""
    return scene.RouteAtlas.single(track), scene.conflict_table(track)


_ROUTE = np.zeros(1, dtype=np.int64)


def _others(neighbours: list[FusedNeighbour]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The neighbours as the shared scene's "others" [1, M]: means [1, M, 5], variances, routes, ages, valid
    (no neighbour: one invalid row, so every reduction has something to reduce). The three calls of a tick
    (car ahead, conflict, observation) share one conversion of the same neighbours."""
    key = tuple(id(n) for n in neighbours)
    if _LAST_OTHERS and _LAST_OTHERS[0] == key:
        return _LAST_OTHERS[2]
    if not neighbours:
        out = (np.zeros((1, 1, 5)), np.zeros((1, 1, 5)), np.zeros((1, 1), np.int64), np.zeros((1, 1)),
               np.zeros((1, 1), bool))
    else:
        ages = np.array([[n.age_s for n in neighbours]])
        out = (np.array([[n.mean for n in neighbours]], dtype=float),
               np.array([[n.cov.diagonal() for n in neighbours]], dtype=float), np.zeros(ages.shape, np.int64), ages,
               np.ones(ages.shape, bool))
    _LAST_OTHERS[:] = [key, list(neighbours), out]  # the objects are held so that their ids stay theirs
    return out


_LAST_OTHERS: list = []


def find_ahead(own_mean: np.ndarray, own_var_s: float, neighbours: list[FusedNeighbour], track: Track,
               p: VehicleParams, front_range_m: float | None = None, wall_front_m: float | None = None,
               range_closing_mps: float = 0.0, range_std_m: float = estimation.NOISE.range_std_m) -> Ahead:
    """The car ahead from the beliefs, fused with the front range (`shared.scene.lane_leader`, `ahead_gap`)."""
    atlas, _ = _atlas(track)
    means, var, routes, _, valid = _others(neighbours)
    s = np.array([float(own_mean[0])])
    lead, comm_present, centre = scene.lane_leader(s, _ROUTE, means[..., 0], routes, valid, atlas)
    present, gap, closing = scene.ahead_gap(
        np.array([float(own_mean[3])]), np.array([own_var_s]), comm_present, centre, scene.pick(means[..., 3], lead),
        scene.pick(var[..., 0], lead), np.array([ULTRASONIC_MAX_M if front_range_m is None else front_range_m]),
        np.array([ULTRASONIC_MAX_M if wall_front_m is None else wall_front_m]), np.array([range_closing_mps]),
        p.length_m, range_std_m)
    if not comm_present[0]:
        return Ahead(bool(present[0]), float(gap[0]), float(closing[0]))
    n = neighbours[int(lead[0])]
    return Ahead(True, float(gap[0]), float(closing[0]), n.car_id, float(n.mean[0]), float(n.cov[0, 0]),
                 float(n.mean[3]), n.accel_along_mps2)


def next_conflict(own_s: float, neighbours: list[FusedNeighbour], track: Track, zone_m: float) -> Conflict:
    """Next conflict point and its partner (`shared.scene.next_conflict`): a car within zone_m past a point
    counts as at it (distance <= 0)."""
    atlas, table = _atlas(track)
    means, _, routes, _, valid = _others(neighbours)
    own, partner, present, p_dist = scene.next_conflict(np.array([float(own_s)]), _ROUTE, means[..., 0], routes,
                                                        valid, table, atlas, zone_m)
    if not present[0]:
        return Conflict(float(own[0]), False, scene.BIG_M, 0.0, None)
    n = neighbours[int(partner[0])]
    return Conflict(float(own[0]), True, float(p_dist[0]), float(n.mean[3]), n.car_id)


def observation_values(
    own_mean: np.ndarray, own_cov: np.ndarray, ranges_m: dict[str, float], ahead: Ahead, conflict: Conflict,
    neighbours: list[FusedNeighbour], track: Track, p: VehicleParams, target_speed_mps: float,
    prev_virtual: np.ndarray,
) -> dict[str, float]:
    """Every feature of LAYOUT, in SI units (LAYOUT.encode scales them): `shared.scene.observation_values`."""
    atlas, _ = _atlas(track)
    means, _, routes, ages, valid = _others(neighbours)
    mean = np.asarray(own_mean, float)[None]
    std = np.sqrt(np.maximum(np.diag(own_cov), 0.0))[None]
    ranges = np.array([[ranges_m.get(name, MAX_SENSED_RANGE_M) for name in ("front", "left", "right")]])
    seen = scene.Scene(np.array([ahead.present]), np.array([ahead.gap_m]), np.array([ahead.closing_speed_mps]),
                       np.array([conflict.distance_m]), np.array([conflict.other_present]),
                       np.array([conflict.other_distance_m]), np.array([conflict.other_speed_mps]))
    slots = scene.neighbour_slots(mean, _ROUTE, means, routes, ages, valid, atlas, p.ref_offset_m)
    values = scene.observation_values(mean, std, ranges, seen, atlas.curvature(mean[..., 0], _ROUTE),
                                      atlas.curvature(mean[..., 0] + observation.CURVATURE_PREVIEW_M, _ROUTE),
                                      target_speed_mps, np.asarray(prev_virtual, float)[None], slots)
    return {k: float(v[0]) for k, v in values.items()}


def encode(values: dict[str, float]) -> np.ndarray:
    """LAYOUT-encoded observation [LAYOUT.size] float32."""
    return np.asarray(LAYOUT.encode({k: np.float64(v) for k, v in values.items()}), dtype=np.float32)
