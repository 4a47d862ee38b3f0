"""Functional core of the fleet simulator: an explicit batched state and pure step functions.

Everything is batched `[E, N, ...]` (envs, agents). The true state of each car is the shared model's
track-frame state z = [s, d, e_psi, v, r] on the car's route (`shared.model.FRENET_STATE_NAMES`),
integrated with `shared.estimation.fx` (RK4 of `shared.model.frenet_derivative`, curvature from
`shared.track.curvature_at`): the same maths the car's filter predicts with. Because the truth is
deterministic given the actions, the same state can be stepped under many joint actions
(counterfactual coalitions) and compared exactly.

Several open routes are concatenated into one `TrackArrays` atlas (route r occupies
[offset_r, offset_r + length_r)), so one `to_world` / `curvature_at` call serves every car.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np
import torch

from marlcc.shared import estimation
from marlcc.shared.linearization import command_from_virtual
from marlcc.shared.model import VehicleParams, limit_command
from marlcc.shared.track import TrackArrays, curvature_at, to_world
from marlcc.trainer.scenarios.base import Scenario

BIG_M = 1.0e6


def torch_track_arrays(arrays: TrackArrays, device: torch.device) -> TrackArrays:
    """A TrackArrays with its numpy fields as float32 tensors (shared.track functions then run on torch)."""
    return TrackArrays(*[
        torch.as_tensor(np.asarray(v), dtype=torch.float32, device=device) if isinstance(v, np.ndarray) else v
        for v in arrays
    ])


def torch_params(params: VehicleParams, device: torch.device) -> VehicleParams:
    """Vehicle parameters with array fields as float32 tensors (floats stay floats)."""
    return VehicleParams(**{
        f.name: (torch.as_tensor(getattr(params, f.name), dtype=torch.float32, device=device)
                 if isinstance(getattr(params, f.name), np.ndarray) else getattr(params, f.name))
        for f in fields(params)
    })


def select_params(mask: torch.Tensor, new: VehicleParams, old: VehicleParams) -> VehicleParams:
    """Per-car parameters taken from `new` where mask [E, N], else from `old` (tensor fields)."""
    return VehicleParams(**{f.name: torch.where(mask, getattr(new, f.name), getattr(old, f.name))
                            for f in fields(old)})


class RouteMap:
    """The routes of a scenario as one torch atlas: world poses, curvature and lane coordinates."""

    def __init__(self, scenario: Scenario, device: torch.device) -> None:
        routes = scenario.routes
        self.closed = scenario.closed
        self.lap_m = routes[0].length_m if self.closed else None
        if self.closed:
            arrays = routes[0].arrays
            offsets = [0.0]
        else:
            offsets = list(np.cumsum([0.0] + [r.length_m for r in routes[:-1]]))
            parts = [r.arrays for r in routes]
            s0 = np.concatenate([p.s0 + off for p, off in zip(parts, offsets, strict=True)])
            arrays = TrackArrays(
                s0=s0,
                x0=np.concatenate([p.x0 for p in parts]),
                y0=np.concatenate([p.y0 for p in parts]),
                heading0=np.concatenate([p.heading0 for p in parts]),
                curvature=np.concatenate([p.curvature for p in parts]),
                length=np.concatenate([p.length for p in parts]),
                interior_edges=s0[1:].copy(),
                total_length=float(sum(r.length_m for r in routes)),
                closed=False,
            )
        self.arrays = torch_track_arrays(arrays, device)
        self.offset = torch.tensor(offsets, dtype=torch.float32, device=device)
        self.length = torch.tensor([r.length_m for r in routes], dtype=torch.float32, device=device)
        self.lane = torch.tensor(scenario.lane_of_route, dtype=torch.long, device=device)
        self.lane_offset = torch.tensor(scenario.lane_offset_m, dtype=torch.float32, device=device)
        self.half_width = torch.tensor([0.5 * r.lane_width_m for r in routes], dtype=torch.float32, device=device)

    def global_z(self, z: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
        """z with s moved into atlas coordinates."""
        return torch.cat([(z[..., 0] + self.offset[route]).unsqueeze(-1), z[..., 1:]], dim=-1)

    def local_z(self, zg: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
        return torch.cat([(zg[..., 0] - self.offset[route]).unsqueeze(-1), zg[..., 1:]], dim=-1)

    def pose(self, z: torch.Tensor, route: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """World (x, y, heading) of the reference point of track-frame states z on their routes."""
        x, y, centre_heading = to_world(self.arrays, z[..., 0] + self.offset[route], z[..., 1])
        return x, y, centre_heading + z[..., 2]

    def curvature(self, s: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
        return curvature_at(self.arrays, s + self.offset[route])

    def lane_s(self, s: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
        return s + self.lane_offset[route]

    def wrap_delta(self, delta: torch.Tensor) -> torch.Tensor:
        """Along-lane differences wrapped into [0, lap) on a closed track; unchanged otherwise."""
        if self.lap_m is None:
            return delta
        return torch.remainder(delta, self.lap_m)


def advance(z: torch.Tensor, route: torch.Tensor, u: torch.Tensor, params: VehicleParams, routes: RouteMap,
            dt: float, substeps: int) -> torch.Tensor:
    """The true state after dt under the command u held (zero-order hold), `substeps` RK4 steps of fx."""
    zg = routes.global_z(z, route)
    h = dt / substeps
    for _ in range(substeps):
        zg = estimation.fx(zg, h, u, params, routes.arrays)
    return routes.local_z(zg, route)


def command(action: torch.Tensor, z_est: torch.Tensor, route: torch.Tensor, nominal: VehicleParams,
            routes: RouteMap, dgc: bool) -> torch.Tensor:
    """Actuator command u = [v_cmd, kappa_cmd] from an action, computed on the car's own estimate.

    dgc=True: the action is the virtual control (s'', d'') through the shared feedback linearization.
    dgc=False: the action is raw (longitudinal acceleration, path curvature); v_cmd = v + tau a.
    Both saturate with `limit_command` (nominal parameters: the controller does not know the true ones).
    """
    if dgc:
        kappa = routes.curvature(z_est[..., 0], route)
        return command_from_virtual(action, z_est, nominal, kappa)
    v = z_est[..., 3]
    raw = torch.stack([v + nominal.tau_speed_s * action[..., 0], action[..., 1]], dim=-1)
    return limit_command(raw, v, nominal)


@dataclass
class Context:
    """Who relates to whom at the start of a step, computed once and reused by every counterfactual."""

    leader: torch.Tensor
    """[E, N] long: index of the car ahead in the lane (self where none)."""
    leader_present: torch.Tensor
    """[E, N] bool"""
    near: torch.Tensor
    """[E, N, K] long: the K nearest other cars (world distance)."""
    near_dist: torch.Tensor
    """[E, N, K] their distances (m)."""
    conflict_dist: torch.Tensor
    """[E, N] distance along own route to the next conflict point (BIG_M where none)."""
    partner: torch.Tensor
    """[E, N] long: nearest other car approaching that conflict point on the crossing branch."""
    partner_present: torch.Tensor
    partner_dist: torch.Tensor
    """[E, N] the partner's distance to the conflict point along its route."""


def others_view(own: torch.Tensor) -> torch.Tensor:
    """[E, N] -> [E, N_ego, N_other]: every ego sees every car's true value (the simulator's view)."""
    return own.unsqueeze(-2).expand(*own.shape, own.shape[-1])


def leaders(own_lane_s: torch.Tensor, own_lane: torch.Tensor, other_lane_s: torch.Tensor,
            other_lane: torch.Tensor, valid: torch.Tensor, routes: RouteMap):
    """Car ahead of each ego in its lane, among the others it knows of.

    own_* [E, N]; other_* [E, N_ego, N_other] as ego i sees car j; valid [E, N, N] (False on the diagonal).
    Returns (index [E, N], present [E, N] bool, centre distance along the lane [E, N]).
    """
    n = own_lane_s.shape[-1]
    delta = routes.wrap_delta(other_lane_s - own_lane_s.unsqueeze(-1))
    ok = valid & (other_lane == own_lane.unsqueeze(-1)) & (delta > 0.0)
    delta = torch.where(ok, delta, torch.full_like(delta, BIG_M))
    dist, idx = delta.min(dim=-1)
    present = dist < BIG_M
    idx = torch.where(present, idx, torch.arange(n, device=idx.device).expand_as(idx))
    return idx, present, dist


def conflict_table(scenario: Scenario, device: torch.device) -> torch.Tensor | None:
    """[C, 4] float (route, s, other_route, other_s), or None without conflicts."""
    if not scenario.conflicts:
        return None
    return torch.tensor([[c.route, c.s_m, c.other_route, c.other_s_m] for c in scenario.conflicts],
                        dtype=torch.float32, device=device)


def conflicts(own_s: torch.Tensor, own_route: torch.Tensor, other_s: torch.Tensor, other_route: torch.Tensor,
              valid: torch.Tensor, table: torch.Tensor | None, routes: RouteMap, zone_m: float):
    """Next conflict point of each ego and the nearest other car approaching it on the crossing branch.

    Views as in `leaders`. A car still within `zone_m` past a conflict point counts as at it
    (distance <= 0). Returns (own distance [E, N] (BIG_M: none), partner index, partner present,
    partner distance along its route to the point).
    """
    e, n = own_s.shape
    arange = torch.arange(n, device=own_s.device).expand(e, n)
    if table is None:
        big = torch.full_like(own_s, BIG_M)
        return big, arange, torch.zeros_like(own_s, dtype=torch.bool), big
    c_route, c_s, c_other, c_other_s = table.long()[:, 0], table[:, 1], table.long()[:, 2], table[:, 3]
    dist = routes.wrap_delta(c_s - own_s.unsqueeze(-1) + zone_m) - zone_m  # [E, N, C]
    dist = torch.where((own_route.unsqueeze(-1) == c_route) & (dist >= -zone_m), dist, torch.full_like(dist, BIG_M))
    own, which = dist.min(dim=-1)  # [E, N]
    cross_route, cross_s = c_other[which], c_other_s[which]
    d_other = routes.wrap_delta(cross_s.unsqueeze(-1) - other_s + zone_m) - zone_m  # [E, i, j]
    ok = valid & (other_route == cross_route.unsqueeze(-1)) & (own < BIG_M).unsqueeze(-1) & (d_other >= -zone_m)
    d_other = torch.where(ok, d_other, torch.full_like(d_other, BIG_M))
    p_dist, partner = d_other.min(dim=-1)
    present = p_dist < BIG_M
    return own, torch.where(present, partner, arange), present, p_dist


def nearest(x: torch.Tensor, y: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices [E, N, k] and distances of each car's k nearest other cars (k <= N - 1)."""
    n = x.shape[-1]
    dx = x.unsqueeze(-1) - x.unsqueeze(-2)
    dy = y.unsqueeze(-1) - y.unsqueeze(-2)
    dist = torch.sqrt(dx * dx + dy * dy) + torch.eye(n, device=x.device) * BIG_M
    d, idx = torch.topk(dist, k, dim=-1, largest=False)
    return idx, d


def build_context(z: torch.Tensor, route: torch.Tensor, routes: RouteMap, table: torch.Tensor | None,
                  k_near: int, zone_m: float) -> Context:
    x, y, _ = routes.pose(z, route)
    n = z.shape[-2]
    valid = ~torch.eye(n, dtype=torch.bool, device=z.device)
    lane_s, lane = routes.lane_s(z[..., 0], route), routes.lane[route]
    leader, present, _ = leaders(lane_s, lane, others_view(lane_s), others_view(lane), valid, routes)
    near, near_dist = nearest(x, y, min(k_near, n - 1))
    own, partner, p_present, p_dist = conflicts(z[..., 0], route, others_view(z[..., 0]), others_view(route),
                                                valid, table, routes, zone_m)
    return Context(leader, present, near, near_dist, own, partner, p_present, p_dist)


def gather_agents(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values [..., N] picked at idx [E, N(, K)] for every leading batch dim of values."""
    lead = values.shape[:-1]
    flat_idx = idx.reshape(idx.shape[0], *([1] * (len(lead) - 1)), -1).expand(*lead, -1)
    return values.gather(-1, flat_idx).reshape(*lead, *idx.shape[1:])


def replace_rows(mask: torch.Tensor, new, old):
    """Dataclass of tensors: rows where `mask` [E] (broadcast over trailing dims) from `new`, else `old`."""
    out = {}
    for f in fields(old):
        a, b = getattr(new, f.name), getattr(old, f.name)
        if isinstance(b, torch.Tensor):
            m = mask.reshape(-1, *([1] * (b.dim() - 1)))
            out[f.name] = torch.where(m, a, b)
        elif isinstance(b, VehicleParams):
            out[f.name] = select_params(mask.reshape(-1, 1), a, b)
        else:
            out[f.name] = b
    return replace(old, **out)
