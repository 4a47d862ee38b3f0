"""Car-like sensing: ultrasonic ranges ray-cast against walls and other cars, and the IMU.

Ranges use `shared.sensors` (beam_origins, cast_ranges with the beam's cone, box_edges for the
other cars' footprints), then noise, dropouts and the 0.03-4.5 m limits. Walls are culled per route
and along-track bin to the segments any beam can see from inside the lane (`WallIndex`, built by
exhaustive ray casts at construction), and only the K nearest cars are cast against: the result is
the full cast's wherever a beam's nearest hit is in the candidate set (tested against the full cast).
The IMU reads `shared.estimation.hx_imu` of the true state and command, plus noise and a per-car
gyro bias.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from marlcc.shared import sensors
from marlcc.shared.estimation import KNOWN_CARS, hx_imu, wall_segments
from marlcc.shared.model import VehicleParams
from marlcc.shared.track import Track
from marlcc.trainer.scenarios.base import Scenario
from marlcc.trainer.sim.core import gather_agents

FAR_SEGMENT = (1.0e4, 1.0e4, 1.0e4 + 1.0, 1.0e4)
"""Padding for candidate lists: a segment no beam can reach."""


@dataclass(frozen=True)
class SensorConfig:
    range_noise_m: float = sensors.ULTRASONIC_NOISE_M
    """1-sigma ultrasonic noise."""
    range_dropout: float = 0.05
    """Probability that a reading is missing (reads max range, the filter skips it)."""
    range_rate_hz: float = sensors.ULTRASONIC_RATE_HZ
    imu_rate_hz: float = sensors.IMU_RATE_HZ
    accel_noise_mps2: float = sensors.IMU_ACCEL_NOISE_MPS2
    gyro_noise_radps: float = sensors.IMU_GYRO_NOISE_RADPS
    gyro_bias_radps: float = sensors.IMU_GYRO_BIAS_RADPS
    """1-sigma of the per-car turn-on gyro bias."""
    rays_per_beam: int = 3
    near_cars: int = KNOWN_CARS
    """Other cars cast against (the nearest ones)."""

    def validate(self) -> None:
        if not 0.0 <= self.range_dropout < 1.0:
            raise ValueError(f"SensorConfig.range_dropout must be in [0, 1), got {self.range_dropout}")
        if self.rays_per_beam < 1 or self.near_cars < 0:
            raise ValueError(f"SensorConfig: rays_per_beam >= 1 and near_cars >= 0, got {self}")


def mounts_for(params: VehicleParams) -> tuple[sensors.Mount, ...]:
    """The five range finders placed on a car of the given body size (toy car: `shared.sensors.MOUNTS`)."""
    return sensors.toy_mounts(float(params.length_m), float(params.width_m))


def coarse_track(track: Track, max_sagitta_m: float = 0.005) -> Track:
    """The track with its wall polylines as coarse as `max_sagitta_m` chord error allows on its tightest wall.

    Fewer segments make every ray cast cheaper; 5 mm is half the ultrasonic noise.
    """
    curv = [abs(seg.curvature_per_m) for seg in track.segments if abs(seg.curvature_per_m) > 1e-12]
    if not curv:
        return replace(track, wall_step_m=max(track.wall_step_m, 0.25 * track.length_m))
    tightest = min(1.0 / k for k in curv) - track.half_width_m
    return replace(track, wall_step_m=max(track.wall_step_m, math.sqrt(8.0 * tightest * max_sagitta_m)))


def merge_collinear(walls: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """Join consecutive wall segments that continue each other in the same direction (straights)."""
    out = [walls[0].copy()]
    for seg in walls[1:]:
        last = out[-1]
        d1, d2 = last[2:] - last[:2], seg[2:] - seg[:2]
        touching = np.allclose(last[2:], seg[:2], atol=1e-9)
        cross = d1[0] * d2[1] - d1[1] * d2[0]
        if touching and abs(cross) <= tol * np.linalg.norm(d1) * np.linalg.norm(d2) and d1 @ d2 > 0:
            last[2:] = seg[2:]
        else:
            out.append(seg.copy())
    return np.array(out)


def scenario_walls(scenario: Scenario) -> np.ndarray:
    """[M, 4] walls of all routes (coarsened, straights merged), without pieces inside another route's lane."""
    pieces = []
    for i, track in enumerate(scenario.routes):
        walls = coarse_track(track).walls
        mid = 0.5 * (walls[:, :2] + walls[:, 2:])
        keep = np.ones(len(walls), dtype=bool)
        for j, other in enumerate(scenario.routes):
            if j != i:
                _, centre = other.centreline(0.25 * other.half_width_m)
                dist = np.min(np.linalg.norm(mid[:, None, :] - centre[None, :, :], axis=-1), axis=1)
                keep &= dist > 0.9 * other.half_width_m
        # Merge only runs of kept neighbours: a removed piece breaks the polyline.
        kept = np.nonzero(keep)[0]
        for run in np.split(kept, np.nonzero(np.diff(kept) > 1)[0] + 1):
            if len(run):
                pieces.append(merge_collinear(walls[run]))
    return np.vstack(pieces)


def _hit_indices(walls: np.ndarray, ox: np.ndarray, oy: np.ndarray, ang: np.ndarray) -> np.ndarray:
    """Index of the nearest wall each ray [R] hits within sensor range (-1 for a miss)."""
    x1, y1, x2, y2 = (walls[None, :, k] for k in range(4))
    dist = sensors.ray_segment_distance(ox[:, None], oy[:, None], np.cos(ang)[:, None], np.sin(ang)[:, None],
                                        x1, y1, x2, y2, np.inf)
    best = np.argmin(dist, axis=1)
    return np.where(dist[np.arange(len(ox)), best] <= sensors.ULTRASONIC_MAX_M, best, -1)


_TABLES: dict[tuple, list[list[np.ndarray]]] = {}
"""Candidate tables by geometry (building one takes seconds; envs of the same scenario share it)."""


class WallIndex:
    """Candidate walls per (route, along-track bin): every segment a beam hits from poses in the lane."""

    def __init__(self, scenario: Scenario, walls: np.ndarray, mounts: tuple[sensors.Mount, ...],
                 device: torch.device, bin_m: float | None = None) -> None:
        self.bin_m = bin_m or 0.5 * min(r.lane_width_m for r in scenario.routes)
        key = (scenario.routes, mounts, self.bin_m, walls.tobytes())
        if key not in _TABLES:
            fan = np.linspace(-1.5, 1.5, 7) * sensors.ULTRASONIC_BEAM_HALF_ANGLE_RAD
            _TABLES[key] = [self._route_table(track, walls, mounts, fan) for track in scenario.routes]
        tables = _TABLES[key]  # [route][bin][beam] -> wall indices
        self.bins = torch.tensor([len(t) for t in tables], device=device)
        far = len(walls)
        union = [[np.unique(np.concatenate(beams)) for beams in table] for table in tables]
        self.index = torch.as_tensor(_padded(union, far), device=device)  # [R, bins, K]
        self.beam_index = torch.as_tensor(_padded(tables, far), device=device)  # [R, bins, B, K_b]
        padded = np.vstack([walls, np.array(FAR_SEGMENT)[None, :]])
        self.segments = torch.as_tensor(padded, dtype=torch.float32, device=device)  # [M + 1, 4]
        self._columns = tuple(self.segments[:, k].contiguous() for k in range(4))  # x1, y1, x2, y2 [M + 1]
        self.width = self.index.shape[-1]
        self.beam_width = self.beam_index.shape[-1]

    def _route_table(self, track: Track, walls: np.ndarray, mounts, fan: np.ndarray) -> list[list[np.ndarray]]:
        """Per bin and beam: the walls the beam hits with 7 rays across 1.5 times its cone from a 3 x 3 x 3 grid
        of poses (s, d, e_psi) in the bin, and their neighbours along the wall."""
        count = int(math.ceil(track.length_m / self.bin_m))
        hw = track.half_width_m
        grid = np.array(np.meshgrid(np.arange(count), np.array([0.0, 0.5, 1.0]), np.array([-0.6, 0.0, 0.6]) * hw,
                                    np.array([-0.4, 0.0, 0.4]), indexing="ij"))
        b_g, frac, d_g, e_g = (g.reshape(count, -1) for g in grid)
        x, y, centre = track.to_world(((b_g + frac) * self.bin_m).ravel(), d_g.ravel())
        ox, oy, ang = sensors.beam_origins(x, y, centre + e_g.ravel(), mounts)  # [P, B]
        poses = ox.shape[0] // count
        shape = (count, poses, len(mounts), len(fan))
        ang = np.broadcast_to(ang[..., None] + fan, (*ox.shape, len(fan))).reshape(shape)
        ox = np.broadcast_to(ox[..., None], (*ox.shape, len(fan))).reshape(shape)
        oy = np.broadcast_to(oy[..., None], (*oy.shape, len(fan))).reshape(shape)
        table = []
        for c in range(count):
            hits = _hit_indices(walls, ox[c].ravel(), oy[c].ravel(), ang[c].ravel()).reshape(poses, len(mounts), -1)
            beams = []
            for b in range(len(mounts)):
                row = np.unique(hits[:, b][hits[:, b] >= 0])
                beams.append(np.unique(np.clip(np.concatenate([row - 1, row, row + 1]), 0, len(walls) - 1)))
            table.append(beams)
        return table

    def candidates(self, s: torch.Tensor, route: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Wall segments (x1, y1, x2, y2) each [..., K] any beam may see, for cars at along-route s on route."""
        idx = self.index[route, self._bin(s, route)]  # [..., K]
        return tuple(c[idx] for c in self._columns)

    def beam_candidates(self, s: torch.Tensor, route: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Wall segments (x1, y1, x2, y2) each [..., B, K_b]: per beam, the ones it may see (about half of
        `candidates` on the testbed, so half the ray cast)."""
        idx = self.beam_index[route, self._bin(s, route)]  # [..., B, K_b]
        return tuple(c[idx] for c in self._columns)

    def _bin(self, s: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
        b = torch.clamp(torch.floor(s / self.bin_m).long(), min=0)
        return torch.minimum(b, self.bins[route] - 1)


def _padded(rows: list, fill: int) -> np.ndarray:
    """route -> bin -> index array (or -> beam -> index array) as one array [R, bins(, B), K], padded with fill."""
    per_beam = not isinstance(rows[0][0], np.ndarray)
    cells = [(r, b, k, a) for r, table in enumerate(rows) for b, cell in enumerate(table)
             for k, a in enumerate(cell if per_beam else [cell])]
    shape = (len(rows), max(len(t) for t in rows), *((len(rows[0][0]),) if per_beam else ()),
             max(len(a) for *_, a in cells))
    out = np.full(shape, fill, dtype=np.int64)
    for r, b, k, a in cells:
        out[(r, b, k) if per_beam else (r, b)][:len(a)] = a
    return out


def true_ranges(x: torch.Tensor, y: torch.Tensor, heading: torch.Tensor, walls: tuple[torch.Tensor, ...],
                near: torch.Tensor, length_m: torch.Tensor, width_m: torch.Tensor,
                mounts: tuple[sensors.Mount, ...], rays_per_beam: int) -> torch.Tensor:
    """Noise-free ranges [E, N, B] against the candidate walls ([E, N, K], or per beam [E, N, B, K_b] from
    `WallIndex.beam_candidates`) and the footprints of the `near` cars [E, N, K]."""
    ox, oy, ang = sensors.beam_origins(x, y, heading, mounts)
    per_beam = walls[0].dim() == x.dim() + 2
    segs = walls
    if near.shape[-1] > 0:
        cars = sensors.box_edges(*(gather_agents(t, near) for t in (x, y, heading, length_m, width_m)))
        cars = tuple(c.reshape(*c.shape[:-2], -1) for c in cars)  # [E, N, 4K]
        if per_beam:
            cars = tuple(c.unsqueeze(-2).expand(*w.shape[:-1], c.shape[-1]) for w, c in zip(walls, cars, strict=True))
        segs = tuple(torch.cat([w, c], dim=-1) for w, c in zip(walls, cars, strict=True))
    return sensors.cast_ranges(ox, oy, ang, segs, rays_per_beam, per_beam=per_beam)


def full_ranges(x, y, heading, walls: np.ndarray, mounts, rays_per_beam: int) -> torch.Tensor:
    """Reference: the cast against every wall (no culling, no cars), for tests and the wall index check."""
    segs = tuple(torch.as_tensor(w, dtype=x.dtype) for w in wall_segments(walls))
    ox, oy, ang = sensors.beam_origins(x, y, heading, mounts)
    return sensors.cast_ranges(ox, oy, ang, segs, rays_per_beam)


def noisy_ranges(clean: torch.Tensor, noise: torch.Tensor, dropped: torch.Tensor, noise_m: float) -> torch.Tensor:
    """Readings: clean + noise within the sensor limits; a dropped reading reads the maximum range."""
    reading = torch.clamp(clean + noise_m * noise, sensors.ULTRASONIC_MIN_M, sensors.ULTRASONIC_MAX_M)
    return torch.where(dropped, torch.full_like(reading, sensors.ULTRASONIC_MAX_M), reading)


def imu_reading(z: torch.Tensor, u: torch.Tensor, params: VehicleParams, gyro_bias: torch.Tensor,
                noise: torch.Tensor, cfg: SensorConfig) -> torch.Tensor:
    """[E, N, 3] (a_x, a_y, yaw rate) the IMU reads: hx_imu of the truth + white noise + gyro bias."""
    clean = hx_imu(z, u, params)
    scale = torch.tensor([cfg.accel_noise_mps2, cfg.accel_noise_mps2, cfg.gyro_noise_radps], device=z.device)
    bias = torch.stack([torch.zeros_like(gyro_bias), torch.zeros_like(gyro_bias), gyro_bias], dim=-1)
    return clean + noise * scale + bias
