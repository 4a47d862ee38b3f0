"""merge: an on-ramp joining a one-lane main road.

| item        | value |
| ----------- | ----- |
| agents      | N full-size cars (default 10): 2/3 start on the main road, 1/3 on the ramp; 30 % IDM humans |
| observation | `shared.observation.LAYOUT`; before the merge the queue is virtual (by distance past the merge) |
| action      | virtual control (s'', d'') in m/s^2 (raw accel/curvature with `dgc=False`) |
| reward      | speed tracking (12 m/s), close spacing, jerk, fuel, J_safe (headway, merge), collisions, progress |
| termination | any collision; otherwise the horizon (40 s). Cars that reach the end re-enter at their route's start |

The ramp is a straight at 6 degrees, then an arc that ends tangent to the main road at the merge
point; from there both routes share the lane. Both routes are one lane (id 0) ordered by the
distance past the merge point, so a ramp car follows the main-road car just ahead of it.
"""

from __future__ import annotations

import math

import numpy as np

from marlcc.shared.track import Segment, Track
from marlcc.trainer.scenarios.base import Conflict, Scenario, Spawn


def _routes(before_m: float, after_m: float, lane_width_m: float, angle_rad: float, arc_m: float):
    """(main, ramp, s of the merge point on main, on ramp)."""
    main = Track("main", (Segment(before_m + after_m),), lane_width_m, (-before_m, 0.0), 0.0, wall_step_m=2.0)
    straight = before_m - arc_m
    probe = Track("probe", (Segment(straight), Segment(arc_m, -angle_rad / arc_m)), lane_width_m,
                  (0.0, 0.0), angle_rad)
    end_x, end_y, _ = probe.to_world(np.array([probe.length_m]), np.array([0.0]))
    ramp = Track("ramp", (Segment(straight), Segment(arc_m, -angle_rad / arc_m), Segment(after_m)), lane_width_m,
                 (-float(end_x[0]), -float(end_y[0])), angle_rad, wall_step_m=2.0)
    return main, ramp, before_m, straight + arc_m


class Merge(Scenario):
    name = "merge"

    def __init__(self, num_agents: int = 10, human_fraction: float = 0.3, target_speed_mps: float = 12.0,
                 horizon_s: float = 40.0) -> None:
        if not 2 <= num_agents <= 40:
            raise ValueError(f"merge: num_agents must be in 2..40, got {num_agents}")
        main, ramp, s_main, s_ramp = _routes(150.0, 100.0, 3.6, math.radians(6.0), 40.0)
        self.routes = (main, ramp)
        self.lane_of_route = (0, 0)
        self.lane_offset_m = (-s_main, -s_ramp)
        self.conflicts = (Conflict(0, s_main, 1, s_ramp), Conflict(1, s_ramp, 0, s_main))
        self.set_road_traffic(num_agents, human_fraction, target_speed_mps, horizon_s)
        self.validate()

    def spawn(self, rng: np.random.Generator, num_envs: int) -> Spawn:
        shape = (num_envs, self.num_agents)
        on_ramp = (np.arange(self.num_agents) % 3) == 2
        route = np.tile(on_ramp.astype(np.int64), (num_envs, 1))
        rank = np.where(on_ramp, np.cumsum(on_ramp) - 1, np.cumsum(~on_ramp) - 1)
        headway = self.standstill_m + self.vehicle.length_m + 1.2 * self.target_speed_mps
        merge_s = np.where(on_ramp, -self.lane_offset_m[1], -self.lane_offset_m[0])
        s = merge_s - 20.0 - rank * headway + np.where(on_ramp, -0.5 * headway, 0.0) - rng.uniform(0.0, 3.0, shape)
        return Spawn(
            route=route,
            s_m=np.maximum(s, 0.0),
            speed_mps=rng.uniform(0.8, 1.0, size=shape) * self.target_speed_mps,
            human=self.choose_humans(rng, num_envs, np.ones(self.num_agents, dtype=bool)),
            scripted=np.zeros(shape, dtype=bool),
        )
