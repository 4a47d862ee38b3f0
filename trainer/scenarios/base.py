"""The one small interface every scenario implements, and the registry of scenario files.

A scenario is data: the routes (tracks) cars drive, which routes share a lane (for who is ahead of
whom), the conflict points between routes, the car model, targets and timing, and `spawn`, which
places the fleet at the start of an episode. `respawn` serves open roads with continuous arrivals.
The simulator (`trainer/sim/`) does everything else the same way for every scenario.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from marlcc.shared.model import FULL_SIZE_CAR, VehicleParams
from marlcc.shared.params import ControlParams
from marlcc.shared.track import Track


@dataclass(frozen=True)
class Conflict:
    """A point where route `route` at `s_m` crosses route `other_route` at `other_s_m` (one direction)."""

    route: int
    s_m: float
    other_route: int
    other_s_m: float


@dataclass(frozen=True)
class Spawn:
    """Initial placement of a batch of episodes, numpy arrays [E, N]."""

    route: np.ndarray
    """int: index into `Scenario.routes`."""
    s_m: np.ndarray
    """Along-route position."""
    speed_mps: np.ndarray
    """Initial speed."""
    human: np.ndarray
    """bool: human-driven (IDM, not learning, not connected)."""
    scripted: np.ndarray
    """bool: follows `Scenario.scripted_speed` (the ring's disturbed leader); not learning."""


@dataclass(frozen=True)
class IdmParams:
    """Intelligent Driver Model (Treiber et al. 2000) of the human drivers."""

    desired_speed_mps: float
    time_headway_s: float
    standstill_m: float
    max_accel_mps2: float
    comfort_decel_mps2: float
    exponent: float = 4.0
    accel_noise_mps2: float = 0.0
    """1-sigma white noise on the human's acceleration (drawn once per step, so counterfactuals agree)."""


class Scenario(ABC):
    """Base of every scenario. Subclasses set the attributes below in `__init__` and implement `spawn`."""

    name: str = ""
    routes: tuple[Track, ...]
    """The paths cars drive. Either one closed track, or open tracks that start with a straight."""
    lane_of_route: tuple[int, ...]
    """Routes with the same lane id form one queue (leader/follower), ordered by s + lane_offset."""
    lane_offset_m: tuple[float, ...]
    """Added to s on a route to give the position along its lane (merge: distance past the merge point)."""
    conflicts: tuple[Conflict, ...]
    """Both directions of every crossing."""
    vehicle: VehicleParams
    num_agents: int
    human_fraction: float
    target_speed_mps: float
    standstill_m: float
    """Gap kept at rest by the spacing policy and in rewards."""
    time_headway_s: float
    """Constant time-headway spacing policy: desired gap = standstill + headway * v."""
    idm: IdmParams
    dt_s: float = 0.05
    substeps: int = 2
    horizon_steps: int = 800
    exit_margin_m: float = 5.0
    """On open routes a car this close to the route's end leaves and re-enters (continuous arrivals)."""
    comm_range_m: float = 10.0
    """Radio range of the belief broadcast."""
    two_sided_spacing: bool = False
    """Reward: penalize gaps above the spacing policy too (platoons), not only below."""

    @property
    def closed(self) -> bool:
        return len(self.routes) == 1 and self.routes[0].closed

    @abstractmethod
    def spawn(self, rng: np.random.Generator, num_envs: int) -> Spawn:
        """Placement of `num_envs` new episodes."""

    def control_params(self) -> ControlParams:
        """The classical controllers' and crossing features' parameters (`shared.params`): the scenario's spacing
        policy and vehicle; conflict zone and FCFS stop margin half a lane width plus half a car length."""
        clear_m = 0.5 * max(r.lane_width_m for r in self.routes) + 0.5 * self.vehicle.length_m
        return ControlParams(standstill_m=self.standstill_m, time_headway_s=self.time_headway_s,
                             max_accel_mps2=self.vehicle.max_accel_mps2, clearance_s=1.5, stop_margin_m=clear_m,
                             zone_m=clear_m)

    def scripted_speed(self, t_s: np.ndarray) -> np.ndarray:
        """Speed profile of scripted cars at episode times t_s (default: the target speed)."""
        return np.full_like(t_s, self.target_speed_mps, dtype=np.float64)

    def respawn_s(self, route: np.ndarray) -> np.ndarray:
        """Where a car that left re-enters on `route` (open routes): the route's start."""
        return np.zeros_like(route, dtype=np.float64)

    def choose_humans(self, rng: np.random.Generator, num_envs: int, eligible: np.ndarray) -> np.ndarray:
        """[E, N] bool: round(human_fraction * eligible count) humans drawn among `eligible` agents [N]."""
        count = int(round(self.human_fraction * int(eligible.sum())))
        human = np.zeros((num_envs, self.num_agents), dtype=bool)
        idx = np.nonzero(eligible)[0]
        for e in range(num_envs):
            human[e, rng.choice(idx, size=count, replace=False)] = True
        return human

    def set_road_traffic(self, num_agents: int, human_fraction: float, target_speed_mps: float,
                         horizon_s: float) -> None:
        """Full-size cars on public-road geometry (intersection, merge): vehicle, spacing policy, IDM humans,
        20 Hz steps without substeps and an 80 m radio range."""
        self.vehicle = FULL_SIZE_CAR
        self.num_agents, self.human_fraction = num_agents, human_fraction
        self.target_speed_mps = target_speed_mps
        self.standstill_m, self.time_headway_s = 2.0, 0.6
        self.idm = IdmParams(desired_speed_mps=target_speed_mps, time_headway_s=1.2, standstill_m=2.0,
                             max_accel_mps2=1.5, comfort_decel_mps2=2.0)
        self.dt_s, self.substeps = 0.05, 1
        self.horizon_steps = int(round(horizon_s / self.dt_s))
        self.comm_range_m = 80.0

    def validate(self) -> None:
        """Fail early with a message naming the bad value."""
        if not 0.0 <= self.human_fraction < 1.0:
            raise ValueError(f"{self.name}: human_fraction must be in [0, 1), got {self.human_fraction}")
        if self.num_agents < 1:
            raise ValueError(f"{self.name}: num_agents must be >= 1, got {self.num_agents}")
        if len(self.lane_of_route) != len(self.routes) or len(self.lane_offset_m) != len(self.routes):
            raise ValueError(f"{self.name}: lane_of_route and lane_offset_m need one entry per route")
        if len(self.routes) > 1 and any(r.closed for r in self.routes):
            raise ValueError(f"{self.name}: several routes must all be open tracks")


def spread_on_loop(rng: np.random.Generator, num_envs: int, num_agents: int, lap_m: float, jitter_m: float):
    """Evenly spaced along-track positions on a closed loop with a random phase and jitter, [E, N]."""
    base = -np.arange(num_agents) * (lap_m / num_agents)  # agent 0 leads, agent 1 follows it, ...
    phase = rng.uniform(0.0, lap_m, size=(num_envs, 1))
    jitter = rng.uniform(-jitter_m, jitter_m, size=(num_envs, num_agents))
    return np.mod(base[None, :] + phase + jitter, lap_m)
