"""The trainer's belief filter: the shared UKF (`shared.ukf`, the one the car runs) batched over [E, N].

State z = [s, d, e_psi, v, r] in the track frame of the agent's route (local s); the models are
`shared.estimation`'s (`fx` under the applied command, `hx_imu`, `hx_ranges`), the noise
`shared.estimation.NoiseModel`, and the update rules the car's (`vehicle.estimator`): the IMU gated
jointly; each range beam gated on its own, then the kept set jointly; a beam with an ambiguous prediction
skipped. What is trainer-only here is the route-local frame and the data association that restricts the
ray cast to the segments seen at the mean (`associate`, for speed; `full_range_model` is exact).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from marlcc.shared import estimation, sensors, ukf
from marlcc.shared.estimation import NOISE, NoiseModel
from marlcc.shared.model import VehicleParams
from marlcc.trainer.sim.core import RouteMap

ASSOCIATED_PER_RAY = 3
"""Segments kept per ray by the data association (`associate`): the hit one and its two neighbours."""


@dataclass
class Belief:
    mean: torch.Tensor
    """[E, N, 5] local track-frame mean."""
    cov: torch.Tensor
    """[E, N, 5, 5]"""


def _to_global(pts: torch.Tensor, routes: RouteMap, route: torch.Tensor) -> torch.Tensor:
    """Route-local states [E, N, K, 5] -> atlas coordinates (s + the route's offset)."""
    return torch.cat([(pts[..., 0] + routes.offset[route.unsqueeze(-1)]).unsqueeze(-1), pts[..., 1:]], dim=-1)


def predict(b: Belief, u: torch.Tensor, dt: float, params: VehicleParams, routes: RouteMap, route: torch.Tensor,
            noise: NoiseModel = NOISE) -> Belief:
    """Prior after dt under the applied command u [E, N, 2] (`shared.ukf.predict`)."""
    r = route.unsqueeze(-1)

    def fx(pts: torch.Tensor) -> torch.Tensor:
        out = estimation.fx(_to_global(pts, routes, route), dt, u.unsqueeze(-2), params, routes.arrays)
        return torch.cat([(out[..., 0] - routes.offset[r]).unsqueeze(-1), out[..., 1:]], dim=-1)

    q = torch.as_tensor(noise.process_cov(dt), dtype=b.cov.dtype, device=b.cov.device)
    mean, cov, _ = ukf.predict(b.mean, b.cov, fx, q, routes.lap_m)
    return Belief(mean, cov)


def update(b: Belief, measured: torch.Tensor, hx: Callable[[torch.Tensor], torch.Tensor], r_var: torch.Tensor,
           lap_m: float | None, valid: torch.Tensor | None = None, per_component_gate: bool = False,
           max_spread: float = float("inf")) -> tuple[Belief, ukf.Updated]:
    """Posterior after measurement `measured` [E, N, m] (NaN: missing; `valid` [E, N, m] selects more) with model
    hx(sigma points [E, N, 11, 5]) -> [..., 11, m] and variances r_var ([m] or [E, N, m]) (`shared.ukf.update`)."""
    out = ukf.update(b.mean, b.cov, measured, hx, r_var, lap_m, valid=valid, per_component_gate=per_component_gate,
                     max_spread=max_spread)
    return Belief(out.x, out.P), out


def imu_model(u: torch.Tensor, params: VehicleParams) -> Callable[[torch.Tensor], torch.Tensor]:
    return lambda pts: estimation.hx_imu(pts, u.unsqueeze(-2), params)


def _beam_rays(z_g: torch.Tensor, routes: RouteMap, mounts, rays_per_beam: int):
    """Ray origins and directions [..., B, R] from track-frame states in atlas coordinates."""
    x, y, heading = estimation.world_pose(z_g, routes.arrays)
    ox, oy, ang = sensors.beam_origins(x, y, heading, mounts)
    a = ang.unsqueeze(-1) + torch.tensor(sensors.ray_offsets(rays_per_beam), device=z_g.device)
    return ox.unsqueeze(-1), oy.unsqueeze(-1), torch.cos(a), torch.sin(a)


def associate(mean: torch.Tensor, routes: RouteMap, route: torch.Tensor, segments: tuple[torch.Tensor, ...],
              mounts, rays_per_beam: int, per_ray: int = ASSOCIATED_PER_RAY, walls: int | None = None):
    """Data association at the mean: the segment each ray hits and its neighbours, from candidates [E, N, M]
    (or per beam [E, N, B, M], `sensing.WallIndex.beam_candidates`).

    Returns the associated segments (x1, y1, x2, y2) [E, N, B, R, per_ray], hit [E, N, B, R, per_ray]
    (False: the ray hits nothing in range at the mean) and, with `walls` (how many of the candidates are walls,
    the rest being cars), the ranges [E, N, B] at the mean against those walls alone (None without).
    Candidates are sorted by wall index, so the neighbours of the hit in the list are the adjacent pieces
    of the same polyline wall (or edges of the same car box): a sigma point's ray may move on to them.
    """
    ox, oy, dx, dy = _beam_rays(routes.global_z(mean, route), routes, mounts, rays_per_beam)
    per_beam = segments[0].dim() == mean.dim() + 1
    x1, y1, x2, y2 = (s.unsqueeze(-2) if per_beam else s[..., None, None, :] for s in segments)  # [E, N, B|1, 1, M]
    dist = sensors.ray_segment_distance(ox.unsqueeze(-1), oy.unsqueeze(-1), dx.unsqueeze(-1), dy.unsqueeze(-1),
                                        x1, y1, x2, y2, 1.0e9)
    best, nearest = dist.min(dim=-1, keepdim=True)
    spread = torch.arange(per_ray, device=mean.device) - per_ray // 2
    idx = (nearest + spread).clamp(0, dist.shape[-1] - 1)
    seg = tuple(s.expand(*dist.shape).gather(-1, idx) for s in (x1, y1, x2, y2))
    wall_ranges = None
    if walls is not None:
        wall_ranges = torch.clamp(dist[..., :walls].amin(-1).amin(-1), sensors.ULTRASONIC_MIN_M,
                                  sensors.ULTRASONIC_MAX_M)
    return seg, (best <= sensors.ULTRASONIC_MAX_M + 1.0).expand(*idx.shape), wall_ranges


def associated_ranges(pts_g: torch.Tensor, arrays, seg: tuple[torch.Tensor, ...], miss: torch.Tensor, mounts,
                      rays_per_beam: int) -> torch.Tensor:
    """Ranges [..., 11, B] of sigma points (atlas coordinates) against their rays' associated segments."""
    x, y, heading = estimation.world_pose(pts_g, arrays)
    ox, oy, ang = sensors.beam_origins(x, y, heading, mounts)
    a = ang.unsqueeze(-1) + torch.tensor(sensors.ray_offsets(rays_per_beam), device=pts_g.device)
    far = sensors.ULTRASONIC_MAX_M
    dist = sensors.ray_segment_distance(ox[..., None, None], oy[..., None, None], torch.cos(a).unsqueeze(-1),
                                        torch.sin(a).unsqueeze(-1), *seg, far)
    dist = torch.where(miss, torch.full_like(dist, far), dist)
    return torch.clamp(dist.amin(-1).amin(-1), sensors.ULTRASONIC_MIN_M, sensors.ULTRASONIC_MAX_M)


def range_model(routes: RouteMap, route: torch.Tensor, assoc: tuple[torch.Tensor, ...], hit: torch.Tensor,
                mounts, rays_per_beam: int) -> Callable[[torch.Tensor], torch.Tensor]:
    """Expected ranges of sigma points [E, N, 11, 5]: each ray against its associated segments only.

    This is `shared.estimation.hx_ranges` restricted to the walls/cars seen at the mean (the same ray
    geometry, `shared.sensors.ray_segment_distance`, the same cone, limits and nearest-ray rule),
    which keeps the cost at a few segments per ray and sigma point instead of every candidate.
    """
    seg = tuple(s.unsqueeze(-4) for s in assoc)  # [E, N, 1, B, R, K]
    miss = ~hit.unsqueeze(-4)

    def hx(pts: torch.Tensor) -> torch.Tensor:
        return associated_ranges(_to_global(pts, routes, route), routes.arrays, seg, miss, mounts, rays_per_beam)

    return hx


def full_range_model(routes: RouteMap, route: torch.Tensor, segments: tuple[torch.Tensor, ...], mounts,
                     rays_per_beam: int) -> Callable[[torch.Tensor], torch.Tensor]:
    """`shared.estimation.hx_ranges` on sigma points against every candidate segment [E, N, M] (exact, slower)."""
    segs = tuple(s.unsqueeze(-2) for s in segments)

    def hx(pts: torch.Tensor) -> torch.Tensor:
        return estimation.hx_ranges(_to_global(pts, routes, route), routes.arrays, segs, mounts, rays_per_beam)

    return hx


def imu_variance(noise: NoiseModel, device: torch.device) -> torch.Tensor:
    a, g = noise.imu_accel_std_mps2 ** 2, noise.imu_gyro_std_radps ** 2
    return torch.tensor([a, a, g], device=device)
