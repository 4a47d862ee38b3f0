"""testbed: the toy figure-eight of `shared.track.testbed()`, five 1:10 cars: the world the HIL emulator runs.

| item        | value |
| ----------- | ----- |
| agents      | 5 toy cars (`shared.model.TOY_CAR`, randomized) on one closed 16.1 m lap; 30 % IDM humans (2 of 5) |
| observation | `shared.observation.LAYOUT` (46 features) from the car's belief, sensors and received messages |
| action      | virtual control (s'', d'') in m/s^2 through the shared feedback linearization (raw with `dgc=False`) |
| reward      | speed tracking (0.9 m/s), close spacing, jerk, fuel, J_safe (headway, crossing), collisions, progress |
| termination | any collision (car-car or wall) ends the episode; otherwise the 40 s horizon (800 steps at 20 Hz) |

`track` (`marlcc-train train --track FILE`) puts the same cars on another map: a built-in name or a
track file (`shared.track_file`); its crossings come from its geometry.

The figure-eight crosses itself once (`Track.conflict_points`): the two passes of the lap meet there,
half a lap apart. Five evenly spaced cars at equal speeds never meet at the crossing (the lap is 2.5
spacings between the passes); bunching makes them meet, which is what the policy must learn to avoid.
"""

from __future__ import annotations

import numpy as np

from marlcc.shared.model import TOY_CAR
from marlcc.shared.track import by_name
from marlcc.trainer.scenarios.base import Conflict, IdmParams, Scenario, Spawn, spread_on_loop


class Testbed(Scenario):
    name = "testbed"

    def __init__(self, num_agents: int = 5, human_fraction: float = 0.3, target_speed_mps: float = 0.9,
                 horizon_s: float = 40.0, track: str = "testbed") -> None:
        track = by_name(track)  # the figure-eight, or a lab's own map from a track file (`--track FILE`)
        self.routes = (track,)
        self.lane_of_route = (0,)
        self.lane_offset_m = (0.0,)
        self.conflicts = tuple(
            c for a, b in track.conflict_points for c in (Conflict(0, a, 0, b), Conflict(0, b, 0, a))
        )
        self.vehicle = TOY_CAR
        self.num_agents = num_agents
        self.human_fraction = human_fraction
        self.target_speed_mps = target_speed_mps
        self.standstill_m = 0.3
        self.time_headway_s = 0.6
        self.idm = IdmParams(desired_speed_mps=target_speed_mps, time_headway_s=1.0, standstill_m=0.3,
                             max_accel_mps2=0.8, comfort_decel_mps2=1.2)
        self.dt_s = 0.05
        self.substeps = 2
        self.horizon_steps = int(round(horizon_s / self.dt_s))
        self.validate()

    def spawn(self, rng: np.random.Generator, num_envs: int) -> Spawn:
        shape = (num_envs, self.num_agents)
        lap = self.routes[0].length_m
        return Spawn(
            route=np.zeros(shape, dtype=np.int64),
            s_m=spread_on_loop(rng, num_envs, self.num_agents, lap, jitter_m=0.25 * lap / self.num_agents),
            speed_mps=rng.uniform(0.5, 1.0, size=shape) * self.target_speed_mps,
            human=self.choose_humans(rng, num_envs, np.ones(self.num_agents, dtype=bool)),
            scripted=np.zeros(shape, dtype=bool),
        )
