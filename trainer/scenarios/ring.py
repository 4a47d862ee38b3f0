"""ring: a platoon on a one-lane ring road (the classic stop-and-go experiment), N = 10..100.

| item        | value |
| ----------- | ----- |
| agents      | N full-size cars (22 on 230 m, Sugiyama 2008); agent 0 a scripted leader (speed dip); 30 % IDM humans |
| observation | `shared.observation.LAYOUT` from belief, sensors, received messages |
| action      | virtual control (s'', d'') in m/s^2 (raw accel/curvature with `dgc=False`) |
| reward      | two-sided spacing error (time headway), speed tracking, jerk, fuel, J_safe, collisions, progress |
| termination | any collision; otherwise the horizon (60 s) |

The target speed is the equilibrium of the spacing policy on the ring: gap = circumference / N - length
= standstill + h v. IDM humans with accel noise are string-unstable at this density and form the
stop-and-go wave; CACC cars damp it.
"""

from __future__ import annotations

import numpy as np

from marlcc.shared.model import FULL_SIZE_CAR
from marlcc.shared.track import ring
from marlcc.trainer.scenarios.base import IdmParams, Scenario, Spawn, spread_on_loop


class Ring(Scenario):
    name = "ring"

    def __init__(self, num_agents: int = 22, human_fraction: float = 0.3, circumference_m: float = 230.0,
                 leader_disturbance: bool = True, dip_mps: float = 3.0, dip_start_s: float = 10.0,
                 dip_duration_s: float = 4.0, horizon_s: float = 60.0) -> None:
        if not 2 <= num_agents <= 100:
            raise ValueError(f"ring: num_agents must be in 2..100, got {num_agents}")
        self.routes = (ring(circumference_m),)
        self.lane_of_route, self.lane_offset_m, self.conflicts = (0,), (0.0,), ()
        self.vehicle = FULL_SIZE_CAR
        self.num_agents, self.human_fraction = num_agents, human_fraction
        self.standstill_m, self.time_headway_s = 2.0, 0.6
        gap = circumference_m / num_agents - self.vehicle.length_m
        # the spacing policy's equilibrium (6.6 m/s at N = 22), capped at 15 m/s: 0.63 g of cornering on the
        # 36.6 m radius. Fewer than ~14 cars leave gaps no speed the ring allows can close (N = 10 would need
        # 27.5 m/s, 2.1 g), a spacing penalty that is the same for every controller.
        self.target_speed_mps = float(np.clip((gap - self.standstill_m) / self.time_headway_s, 2.0, 15.0))
        self.idm = IdmParams(desired_speed_mps=30.0, time_headway_s=1.0, standstill_m=2.0, max_accel_mps2=1.0,
                             comfort_decel_mps2=1.5, accel_noise_mps2=0.2)
        self.leader_disturbance = leader_disturbance
        self.dip = (dip_mps, dip_start_s, dip_duration_s)
        self.dt_s, self.substeps = 0.05, 1
        self.horizon_steps = int(round(horizon_s / self.dt_s))
        self.comm_range_m = 60.0
        self.two_sided_spacing = True
        self.validate()

    def scripted_speed(self, t_s: np.ndarray) -> np.ndarray:
        """Target speed with a smooth dip of `dip_mps` (a raised cosine) from dip_start for dip_duration."""
        depth, start, duration = self.dip
        phase = np.clip((t_s - start) / duration, 0.0, 1.0)
        return self.target_speed_mps - depth * 0.5 * (1.0 - np.cos(2.0 * np.pi * phase))

    def spawn(self, rng: np.random.Generator, num_envs: int) -> Spawn:
        shape = (num_envs, self.num_agents)
        lap = self.routes[0].length_m
        scripted = np.zeros(shape, dtype=bool)
        scripted[:, 0] = self.leader_disturbance
        eligible = np.ones(self.num_agents, dtype=bool)
        eligible[0] = not self.leader_disturbance
        return Spawn(
            route=np.zeros(shape, dtype=np.int64),
            s_m=spread_on_loop(rng, num_envs, self.num_agents, lap, jitter_m=0.5),
            speed_mps=np.full(shape, self.target_speed_mps) + rng.uniform(-0.2, 0.2, size=shape),
            human=self.choose_humans(rng, num_envs, eligible),
            scripted=scripted,
        )
