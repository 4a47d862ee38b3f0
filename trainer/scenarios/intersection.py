"""intersection: a signal-free four-way crossing with continuous arrivals, N up to 20.

| item        | value |
| ----------- | ----- |
| agents      | N full-size cars (default 12), four straight approaches (no turns); 30 % IDM humans (FCFS yielding) |
| observation | `shared.observation.LAYOUT`; the conflict features describe the crossing |
| action      | virtual control (s'', d'') in m/s^2 (raw accel/curvature with `dgc=False`) |
| reward      | speed tracking (5 m/s), close spacing, jerk, fuel, J_safe (headway, crossing), collisions, progress |
| termination | any collision; otherwise the horizon (40 s). A car that leaves re-enters at its approach's start |

Each route is a 2 L straight through the centre; perpendicular routes cross once (4 conflict points).
"""

from __future__ import annotations

import math

import numpy as np

from marlcc.shared.track import Segment, Track
from marlcc.trainer.scenarios.base import Conflict, Scenario, Spawn


def _approaches(half_length_m: float, lane_width_m: float) -> tuple[Track, ...]:
    """East-, north-, west- and southbound straights, each driving on the right of its road."""
    h, off = half_length_m, 0.5 * lane_width_m
    tracks = []
    for k in range(4):
        heading = k * math.pi / 2.0
        c, s = math.cos(heading), math.sin(heading)
        start = (-h * c + off * s, -h * s - off * c)  # back along the heading, shifted to the right
        tracks.append(Track(f"approach{k}", (Segment(2.0 * h),), lane_width_m, start, heading, closed=False,
                            wall_step_m=2.0))
    return tuple(tracks)


def _crossing(a: Track, b: Track) -> tuple[float, float] | None:
    """Along-route positions where straights a and b cross, or None (parallel)."""
    (ax, ay), (bx, by) = a.start_xy, b.start_xy
    adx, ady = math.cos(a.start_heading_rad), math.sin(a.start_heading_rad)
    bdx, bdy = math.cos(b.start_heading_rad), math.sin(b.start_heading_rad)
    den = adx * bdy - ady * bdx
    if abs(den) < 1e-9:
        return None
    t = ((bx - ax) * bdy - (by - ay) * bdx) / den
    u = ((bx - ax) * ady - (by - ay) * adx) / den
    return t, u


class Intersection(Scenario):
    name = "intersection"

    def __init__(self, num_agents: int = 12, human_fraction: float = 0.3, half_length_m: float = 60.0,
                 target_speed_mps: float = 5.0, horizon_s: float = 40.0) -> None:
        if not 4 <= num_agents <= 20:
            raise ValueError(f"intersection: num_agents must be in 4..20, got {num_agents}")
        self.routes = _approaches(half_length_m, 3.6)
        self.lane_of_route = (0, 1, 2, 3)
        self.lane_offset_m = (0.0, 0.0, 0.0, 0.0)
        conflicts = []
        for i, a in enumerate(self.routes):
            for j, b in enumerate(self.routes):
                hit = _crossing(a, b) if i != j else None
                if hit is not None:
                    conflicts.append(Conflict(i, hit[0], j, hit[1]))
        self.conflicts = tuple(conflicts)
        self.set_road_traffic(num_agents, human_fraction, target_speed_mps, horizon_s)
        self.exit_margin_m = 5.0
        self.validate()

    def spawn(self, rng: np.random.Generator, num_envs: int) -> Spawn:
        shape = (num_envs, self.num_agents)
        route = np.tile(np.arange(self.num_agents) % 4, (num_envs, 1))
        rank = np.arange(self.num_agents) // 4
        headway = self.standstill_m + self.vehicle.length_m + 1.5 * self.target_speed_mps
        s = 0.45 * self.routes[0].length_m - rank * headway - rng.uniform(0.0, 10.0, size=shape)
        return Spawn(
            route=route.astype(np.int64),
            s_m=np.maximum(s, 0.0),
            speed_mps=rng.uniform(0.7, 1.0, size=shape) * self.target_speed_mps,
            human=self.choose_humans(rng, num_envs, np.ones(self.num_agents, dtype=bool)),
            scripted=np.zeros(shape, dtype=bool),
        )
