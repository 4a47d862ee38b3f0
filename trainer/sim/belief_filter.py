"""A batched unscented Kalman filter per agent, with the car's models from `shared.estimation`.

State z = [s, d, e_psi, v, r] in the track frame of the agent's route (local s); the models are
`fx` (prediction under the applied command), `hx_imu`, `hx_ranges` and `hx_gap`, and the noise is
`shared.estimation.NoiseModel`: the same filter the car runs with filterpy, batched over [E, N].
Sigma points are Merwe's scaled set with the constants in `shared.features` (alpha=1, beta=2,
kappa=0: centre weight 0 for the mean, 2 for the covariance; 10 points at +-sqrt(5) sigma).

Residuals of e_psi wrap; on a closed track s differences wrap around the lap. Missing or gated
measurement components are removed from the update exactly (their rows of S decoupled, their
Kalman gain zero), which is filterpy's `update(None)` per component. NIS gating at 3 sigma per
component rejects ranges that see a car instead of the wall the model expects.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from marlcc.shared import estimation, features, sensors
from marlcc.shared.estimation import NOISE, NoiseModel
from marlcc.shared.model import STATE_DIM, VehicleParams
from marlcc.shared.xp import wrap_angle
from marlcc.trainer.sim.core import RouteMap

N_SIGMA = 2 * STATE_DIM + 1
_LAMBDA = features.UKF_SIGMA_ALPHA ** 2 * (STATE_DIM + features.UKF_SIGMA_KAPPA) - STATE_DIM
_WM0 = _LAMBDA / (STATE_DIM + _LAMBDA)
_WC0 = _WM0 + 1.0 - features.UKF_SIGMA_ALPHA ** 2 + features.UKF_SIGMA_BETA
_WI = 1.0 / (2.0 * (STATE_DIM + _LAMBDA))
GATE_SIGMA = 3.0
ASSOCIATED_PER_RAY = 3
"""Segments kept per ray by the data association (`associate`): the hit one and its two neighbours."""


@dataclass
class Belief:
    mean: torch.Tensor
    """[E, N, 5] local track-frame mean."""
    cov: torch.Tensor
    """[E, N, 5, 5]"""


def weights(device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    wm = torch.full((N_SIGMA,), _WI, device=device)
    wc = wm.clone()
    wm[0], wc[0] = _WM0, _WC0
    return wm, wc


def sigma_points(b: Belief) -> torch.Tensor:
    """[E, N, 11, 5]: the mean, then mean +- sqrt(n + lambda) times the Cholesky columns."""
    eye = torch.eye(STATE_DIM, device=b.cov.device)
    chol, _ = torch.linalg.cholesky_ex(b.cov + 1e-9 * eye)
    cols = (STATE_DIM + _LAMBDA) ** 0.5 * chol.transpose(-1, -2)  # rows = columns of L
    m = b.mean.unsqueeze(-2)
    return torch.cat([m, m + cols, m - cols], dim=-2)


def _state_residual(x: torch.Tensor, ref: torch.Tensor, lap_m: float | None) -> torch.Tensor:
    """x - ref with the heading error wrapped, and s wrapped on a closed lap."""
    diff = x - ref
    ds = diff[..., 0] if lap_m is None else torch.remainder(diff[..., 0] + 0.5 * lap_m, lap_m) - 0.5 * lap_m
    return torch.cat([ds.unsqueeze(-1), diff[..., 1:2], wrap_angle(diff[..., 2:3]), diff[..., 3:]], dim=-1)


def unscented_mean(points: torch.Tensor, wm: torch.Tensor, lap_m: float | None) -> torch.Tensor:
    """Weighted mean of state sigma points [..., 11, 5], averaging s and e_psi around the centre point."""
    centre = points[..., 0:1, :]
    return centre[..., 0, :] + (wm[:, None] * _state_residual(points, centre, lap_m)).sum(-2)


def predict(b: Belief, u: torch.Tensor, dt: float, params: VehicleParams, routes: RouteMap, route: torch.Tensor,
            noise: NoiseModel = NOISE) -> tuple[Belief, torch.Tensor]:
    """Prior after dt under the applied command u [E, N, 2]; also returns the propagated sigma points."""
    wm, wc = weights(u.device)
    pts = sigma_points(b)
    r = route.unsqueeze(-1)
    pts_g = torch.cat([(pts[..., 0] + routes.offset[r]).unsqueeze(-1), pts[..., 1:]], dim=-1)
    out = estimation.fx(pts_g, dt, u.unsqueeze(-2), params, routes.arrays)
    out = torch.cat([(out[..., 0] - routes.offset[r]).unsqueeze(-1), out[..., 1:]], dim=-1)
    mean = unscented_mean(out, wm, routes.lap_m)
    dev = _state_residual(out, mean.unsqueeze(-2), routes.lap_m)
    cov = torch.einsum("k,...ki,...kj->...ij", wc, dev, dev)
    q = torch.as_tensor(noise.process_cov(dt), dtype=cov.dtype, device=cov.device)
    return Belief(mean, 0.5 * (cov + cov.transpose(-1, -2)) + q), out


def update(b: Belief, measured: torch.Tensor, hx: Callable[[torch.Tensor], torch.Tensor], r_var: torch.Tensor,
           valid: torch.Tensor, lap_m: float | None, gate: bool = True) -> tuple[Belief, torch.Tensor]:
    """Posterior after measurement `measured` [E, N, m] with model hx(sigma points [E, N, 11, 5]) -> [..., 11, m].

    r_var: measurement variances [m] or [E, N, m]; valid [E, N, m] bool selects components; with
    `gate`, components whose innovation exceeds GATE_SIGMA predicted sigmas are dropped too.
    Returns the posterior and the mask of components actually used.
    """
    wm, wc = weights(measured.device)
    pts = sigma_points(b)
    zs = hx(pts)  # [E, N, 11, m]
    z_mean = (wm[:, None] * zs).sum(-2)
    dz = zs - z_mean.unsqueeze(-2)
    dx = _state_residual(pts, b.mean.unsqueeze(-2), lap_m)
    s_cov = torch.einsum("k,...ki,...kj->...ij", wc, dz, dz) + torch.diag_embed(r_var.expand_as(z_mean))
    pxz = torch.einsum("k,...ki,...kj->...ij", wc, dx, dz)
    innov = measured - z_mean
    use = valid
    if gate:
        use = use & (innov.abs() <= GATE_SIGMA * torch.sqrt(torch.diagonal(s_cov, dim1=-2, dim2=-1)))
    keep = use.unsqueeze(-1) & use.unsqueeze(-2)
    eye = torch.eye(measured.shape[-1], dtype=torch.bool, device=measured.device)
    s_cov = torch.where(keep, s_cov, eye.to(s_cov.dtype).expand_as(s_cov))
    pxz = torch.where(use.unsqueeze(-2), pxz, torch.zeros_like(pxz))
    innov = torch.where(use, innov, torch.zeros_like(innov))
    chol, _ = torch.linalg.cholesky_ex(s_cov)
    gain = torch.cholesky_solve(pxz.transpose(-1, -2), chol).transpose(-1, -2)  # K = Pxz S^-1
    mean = b.mean + (gain @ innov.unsqueeze(-1)).squeeze(-1)
    mean = torch.cat([mean[..., :2], wrap_angle(mean[..., 2:3]), mean[..., 3:]], dim=-1)
    if lap_m is not None:
        mean = torch.cat([torch.remainder(mean[..., :1], lap_m), mean[..., 1:]], dim=-1)
    cov = b.cov - gain @ s_cov @ gain.transpose(-1, -2)
    return Belief(mean, 0.5 * (cov + cov.transpose(-1, -2))), use


def imu_model(u: torch.Tensor, params: VehicleParams) -> Callable[[torch.Tensor], torch.Tensor]:
    return lambda pts: estimation.hx_imu(pts, u.unsqueeze(-2), params)


def _beam_rays(z_g: torch.Tensor, routes: RouteMap, mounts, rays_per_beam: int):
    """Ray origins and directions [..., B, R] from track-frame states in atlas coordinates."""
    x, y, heading = estimation.world_pose(z_g, routes.arrays)
    ox, oy, ang = sensors.beam_origins(x, y, heading, mounts)
    a = ang.unsqueeze(-1) + torch.tensor(sensors.ray_offsets(rays_per_beam), device=z_g.device)
    return ox.unsqueeze(-1), oy.unsqueeze(-1), torch.cos(a), torch.sin(a)


def associate(mean: torch.Tensor, routes: RouteMap, route: torch.Tensor, segments: tuple[torch.Tensor, ...],
              mounts, rays_per_beam: int, per_ray: int = ASSOCIATED_PER_RAY):
    """Data association at the mean: the segment each ray hits and its neighbours, from candidates [E, N, M].

    Returns the associated segments (x1, y1, x2, y2) [E, N, B, R, per_ray] and hit [E, N, B, R, per_ray]
    (False: the ray hits nothing in range at the mean).
    Candidates are sorted by wall index, so the neighbours of the hit in the list are the adjacent pieces
    of the same polyline wall (or edges of the same car box): a sigma point's ray may move on to them.
    """
    ox, oy, dx, dy = _beam_rays(routes.global_z(mean, route), routes, mounts, rays_per_beam)
    x1, y1, x2, y2 = (s[..., None, None, :] for s in segments)  # [E, N, 1, 1, M]
    dist = sensors.ray_segment_distance(ox.unsqueeze(-1), oy.unsqueeze(-1), dx.unsqueeze(-1), dy.unsqueeze(-1),
                                        x1, y1, x2, y2, 1.0e9)
    best, nearest = dist.min(dim=-1, keepdim=True)
    spread = torch.arange(per_ray, device=mean.device) - per_ray // 2
    idx = (nearest + spread).clamp(0, dist.shape[-1] - 1)
    seg = tuple(s[..., None, None, :].expand(*dist.shape).gather(-1, idx) for s in segments)
    return seg, (best <= sensors.ULTRASONIC_MAX_M + 1.0).expand(*idx.shape)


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
                mounts, rays_per_beam: int, ranges_fn: Callable = associated_ranges
                ) -> Callable[[torch.Tensor], torch.Tensor]:
    """Expected ranges of sigma points [E, N, 11, 5]: each ray against its associated segments only.

    This is `shared.estimation.hx_ranges` restricted to the walls/cars seen at the mean (the same ray
    geometry, `shared.sensors.ray_segment_distance`, the same cone, limits and nearest-ray rule),
    which keeps the cost at a few segments per ray and sigma point instead of every candidate.
    `ranges_fn` is `associated_ranges` or a compiled copy of it.
    """
    r = route.unsqueeze(-1)
    seg = tuple(s.unsqueeze(-4) for s in assoc)  # [E, N, 1, B, R, K]
    miss = ~hit.unsqueeze(-4)

    def hx(pts: torch.Tensor) -> torch.Tensor:
        pts_g = torch.cat([(pts[..., 0] + routes.offset[r]).unsqueeze(-1), pts[..., 1:]], dim=-1)
        return ranges_fn(pts_g, routes.arrays, seg, miss, mounts, rays_per_beam)

    return hx


def full_range_model(routes: RouteMap, route: torch.Tensor, segments: tuple[torch.Tensor, ...], mounts,
                     rays_per_beam: int) -> Callable[[torch.Tensor], torch.Tensor]:
    """`shared.estimation.hx_ranges` on sigma points against every candidate segment [E, N, M] (exact, slower)."""
    r = route.unsqueeze(-1)
    segs = tuple(s.unsqueeze(-2) for s in segments)

    def hx(pts: torch.Tensor) -> torch.Tensor:
        pts_g = torch.cat([(pts[..., 0] + routes.offset[r]).unsqueeze(-1), pts[..., 1:]], dim=-1)
        return estimation.hx_ranges(pts_g, routes.arrays, segs, mounts, rays_per_beam)

    return hx


def gap_model(ahead_s: torch.Tensor, length_m: float, lap_m: float | None) -> Callable[[torch.Tensor], torch.Tensor]:
    """hx_gap to a car ahead at (age-compensated) along-route position ahead_s [E, N]."""
    return lambda pts: estimation.hx_gap(pts, ahead_s.unsqueeze(-1), length_m, lap_m).unsqueeze(-1)


def imu_variance(noise: NoiseModel, device: torch.device) -> torch.Tensor:
    a, g = noise.imu_accel_std_mps2 ** 2, noise.imu_gyro_std_radps ** 2
    return torch.tensor([a, a, g], device=device)
