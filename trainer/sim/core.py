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

from marlcc.shared import estimation, scene
from marlcc.shared.linearization import command_from_virtual
from marlcc.shared.model import VehicleParams, limit_command
from marlcc.shared.scene import BIG_M, RouteAtlas
from marlcc.shared.track import TrackArrays
from marlcc.trainer.scenarios.base import Scenario


def torch_track_arrays(arrays: TrackArrays, device: torch.device, dtype: torch.dtype = torch.float32) -> TrackArrays:
    """A TrackArrays with its numpy fields as tensors (shared.track functions then run on torch)."""
    return TrackArrays(*[
        torch.as_tensor(np.asarray(v), dtype=dtype, device=device) if isinstance(v, np.ndarray) else v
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


class RouteMap(RouteAtlas):
    """The routes of a scenario as one torch atlas (`shared.scene.RouteAtlas`: world poses, curvature and lane
    coordinates), plus the simulator's conversions to and from atlas coordinates."""

    def __init__(self, scenario: Scenario, device: torch.device, dtype: torch.dtype = torch.float32) -> None:
        routes = scenario.routes
        self.closed = scenario.closed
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
        super().__init__(torch_track_arrays(arrays, device, dtype),
                         torch.tensor(offsets, dtype=dtype, device=device),
                         torch.tensor(scenario.lane_of_route, dtype=torch.long, device=device),
                         torch.tensor(scenario.lane_offset_m, dtype=dtype, device=device),
                         routes[0].length_m if self.closed else None)
        self.length = torch.tensor([r.length_m for r in routes], dtype=dtype, device=device)
        self.half_width = torch.tensor([0.5 * r.lane_width_m for r in routes], dtype=dtype, device=device)

    def global_z(self, z: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
        """z with s moved into atlas coordinates."""
        return torch.cat([(z[..., 0] + self.offset[route]).unsqueeze(-1), z[..., 1:]], dim=-1)

    def local_z(self, zg: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
        return torch.cat([(zg[..., 0] - self.offset[route]).unsqueeze(-1), zg[..., 1:]], dim=-1)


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
    """Car ahead of each ego in its lane, among the others it knows of (`shared.scene.lane_leader`).

    own_* [E, N]; other_* [E, N_ego, N_other] as ego i sees car j; valid [E, N, N] (False on the diagonal).
    Returns (index [E, N] (self where none), present [E, N] bool, centre distance along the lane [E, N]).
    """
    idx, present, dist = scene.lane_leader(own_lane_s, own_lane, other_lane_s, other_lane, valid, routes)
    arange = torch.arange(own_lane_s.shape[-1], device=idx.device).expand_as(idx)
    return torch.where(present, idx, arange), present, dist


def conflict_table(scenario: Scenario, device: torch.device) -> torch.Tensor | None:
    """[C, 4] float (route, s, other_route, other_s), or None without conflicts."""
    if not scenario.conflicts:
        return None
    return torch.tensor([[c.route, c.s_m, c.other_route, c.other_s_m] for c in scenario.conflicts],
                        dtype=torch.float32, device=device)


def conflicts(own_s: torch.Tensor, own_route: torch.Tensor, other_s: torch.Tensor, other_route: torch.Tensor,
              valid: torch.Tensor, table: torch.Tensor | None, routes: RouteMap, zone_m: float):
    """Next conflict point of each ego and the nearest other car approaching it (`shared.scene.next_conflict`).

    Views as in `leaders`. Returns (own distance [E, N] (BIG_M: none), partner index (self where none),
    partner present, partner distance along its route to the point).
    """
    own, partner, present, p_dist = scene.next_conflict(own_s, own_route, other_s, other_route, valid, table,
                                                        routes, zone_m)
    arange = torch.arange(own_s.shape[-1], device=own_s.device).expand_as(own_s)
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
