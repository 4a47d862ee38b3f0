"""The car's own-state belief: the shared unscented Kalman filter (`shared.ukf`) over z = [s, d, e_psi, v, r].

The filter is the one the trainer runs batched (`shared.ukf`, here unbatched in numpy); this class holds the
car's belief and its use of the sensors: models from `shared.estimation` (`fx` in the prediction, driven by
the command last applied; `hx_imu` for the IMU; `hx_ranges` for the ultrasonic ranges to the walls); the
front range is left out when the belief of the car ahead says it is that car the front sensor sees
(`hx_gap`: the own pose is never taken from a peer's belief). The car's uses of it:

- The IMU update is gated jointly (chi-square 99.9 %); a range beam is gated on its own first (a beam that
  sees an unexpected obstacle is dropped, the others still update), then the kept set jointly. A beam whose
  prediction is ambiguous (sigma points disagree by more than AMBIGUOUS_RANGE_STD_M: it grazes an edge or an
  opening) is skipped before gating.
- A sensor that has nothing this tick is simply not updated: predict only.
- Car-only steps: the zero-speed pseudo-measurement (a stopped car), speed-variance inflation (the command
  is not known to have reached the motor) and relocalisation along the track (a position found from the
  ranges, not from the filter's history).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from marlcc.shared import estimation, sensors, ukf
from marlcc.shared.estimation import AMBIGUOUS_RANGE_STD_M
from marlcc.shared.model import STATE_DIM, VehicleParams
from marlcc.shared.track import Track, to_world, wrap_s
from marlcc.shared.ukf import CHI2_999, EIGEN_FLOOR  # noqa: F401  (the car's gates and floor are the filter's)
from marlcc.shared.xp import wrap_angle

ZERO_SPEED_STD = 0.01
"""1-sigma of the zero-speed pseudo-measurement (m/s for the speed, rad/s for the yaw rate)."""
WALLS_MARGIN_M = 0.1
"""Distance beyond the sigma points' reach at which walls stay in the range model (`walls_seen`)."""
WALLS_SLACK_M = 0.3
"""Extra reach of a cached wall set, so that it serves the poses of the next ticks."""


@dataclass
class GateResult:
    """Outcome of one measurement update."""

    used: int
    """Measurement components that updated the belief."""
    rejected: int
    """Components gated out as outliers."""
    nis: float
    """Normalised innovation squared of the kept set (nan if none)."""
    ambiguous: int = 0
    """Of the rejected components, those skipped because their prediction was ambiguous."""


@dataclass
class EstimatorCounters:
    predicts: int = 0
    imu_updates: int = 0
    imu_rejected: int = 0
    range_updates: int = 0
    ranges_rejected: int = 0
    ranges_ambiguous: int = 0
    front_on_car: int = 0
    """Front ranges left out of the update because the believed car ahead was nearer than the walls."""
    pd_repairs: int = 0
    zero_speed_updates: int = 0
    relocalisations: int = 0


def _point_segment_distance(px, py, x1, y1, x2, y2):
    """Distance from points (px, py) to segments (x1, y1)-(x2, y2), broadcast."""
    dx, dy = x2 - x1, y2 - y1
    ax, ay = px - x1, py - y1
    t = np.clip((ax * dx + ay * dy) / np.maximum(dx * dx + dy * dy, 1e-12), 0.0, 1.0)
    return np.hypot(ax - t * dx, ay - t * dy)


def _segments_distance(a: tuple, b: tuple) -> np.ndarray:
    """Distance between segments a = (x1, y1, x2, y2) [M, 1] and b [1, R]: 0 where they cross, else the
    nearest endpoint-to-segment distance. [M, R]"""
    ax1, ay1, ax2, ay2 = a
    bx1, by1, bx2, by2 = b

    def cross(ox, oy, px, py, qx, qy):
        return (px - ox) * (qy - oy) - (py - oy) * (qx - ox)

    crossing = ((cross(bx1, by1, bx2, by2, ax1, ay1) * cross(bx1, by1, bx2, by2, ax2, ay2) <= 0.0)
                & (cross(ax1, ay1, ax2, ay2, bx1, by1) * cross(ax1, ay1, ax2, ay2, bx2, by2) <= 0.0))
    d = np.minimum(np.minimum(_point_segment_distance(ax1, ay1, bx1, by1, bx2, by2),
                              _point_segment_distance(ax2, ay2, bx1, by1, bx2, by2)),
                   np.minimum(_point_segment_distance(bx1, by1, ax1, ay1, ax2, ay2),
                              _point_segment_distance(bx2, by2, ax1, ay1, ax2, ay2)))
    return np.where(crossing, 0.0, d)


class BeliefEstimator:
    """UKF belief of one car on one path of a track map."""

    def __init__(
        self,
        params: VehicleParams,
        track: Track,
        z0: np.ndarray,
        P0: np.ndarray,
        noise: estimation.NoiseModel = estimation.NOISE,
        mounts: tuple[sensors.Mount, ...] = sensors.MOUNTS,
        rays_per_beam: int = 3,
    ) -> None:
        self.params = params
        self.track = track
        self.arrays = track.arrays
        self.lap_m = self.arrays.total_length if self.arrays.closed else None
        self.walls = estimation.wall_segments(track.walls)
        self.noise = noise
        self.mounts = {m.name: m for m in mounts}
        self.rays_per_beam = rays_per_beam
        self.counters = EstimatorCounters()
        self._walls_cache: tuple[np.ndarray, tuple] | None = None
        self.expected_wall_range: dict[str, float] = {}
        """Mount -> range the walls alone give at the belief of the latest range update (the guard's reference)."""
        self.x = np.zeros(STATE_DIM)
        self.P = np.eye(STATE_DIM)
        self.reset(z0, P0)

    # ------------------------------------------------------------------ circular state algebra
    def residual_x(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return ukf.residual(np.asarray(a, dtype=np.float64), b, self.lap_m)

    def add_x(self, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
        return ukf.add(np.asarray(x, dtype=np.float64), dx, self.lap_m)

    # ------------------------------------------------------------------ state
    def reset(self, z0: np.ndarray, P0: np.ndarray) -> None:
        self.x = self.add_x(np.asarray(z0, dtype=np.float64), 0.0)
        self.P, _ = ukf.repair(np.asarray(P0, dtype=np.float64))

    @property
    def mean(self) -> np.ndarray:
        return self.x.copy()

    @property
    def cov(self) -> np.ndarray:
        return self.P.copy()

    def std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.P))

    def is_valid(self, max_position_std_m: float) -> bool:
        """Finite, and along/cross-track std within the bound."""
        x, P = self.x, self.P
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            return False
        return bool(np.sqrt(P[0, 0]) <= max_position_std_m and np.sqrt(P[1, 1]) <= max_position_std_m)

    def _set(self, x: np.ndarray, P: np.ndarray, repaired) -> None:
        self.x, self.P = x, P
        self.counters.pd_repairs += int(repaired)

    # ------------------------------------------------------------------ steps
    def predict(self, dt: float, u: np.ndarray) -> None:
        """Advance by dt under the command applied over it (zero-order hold)."""
        if dt <= 0:
            return
        u = np.asarray(u, dtype=np.float64)

        def fx(sigmas: np.ndarray) -> np.ndarray:
            return estimation.fx(sigmas, dt, np.broadcast_to(u, sigmas.shape[:-1] + (2,)), self.params, self.arrays)

        self._set(*ukf.predict(self.x, self.P, fx, self.noise.process_cov(dt), self.lap_m))
        self.counters.predicts += 1

    def _update(self, z: np.ndarray, hx, R_diag: np.ndarray, per_component_gate: bool,
                max_spread: float = np.inf, joint_gate: bool = True) -> GateResult:
        out = ukf.update(self.x, self.P, z, hx, R_diag, self.lap_m, per_component_gate=per_component_gate,
                         max_spread=max_spread, joint_gate=joint_gate)
        self._set(out.x, out.P, out.repaired)
        used = int(out.used.sum())
        return GateResult(used, len(z) - used, float(out.nis) if out.kept.any() else float("nan"),
                          int(out.ambiguous.sum()))

    def inflate_speed(self, var_mps2: float) -> None:
        """Add var to the speed variance (the command is not known to have reached the motor)."""
        self.P = self.P.copy()
        self.P[3, 3] += var_mps2

    def update_zero_speed(self, std_mps: float = ZERO_SPEED_STD) -> GateResult:
        """Zero-speed pseudo-measurement: speed and yaw rate are 0 (a stopped car; ungated, it is not a sensor)."""
        result = self._update(np.zeros(2), lambda sigmas: sigmas[..., 3:5], np.full(2, std_mps**2),
                              per_component_gate=False, joint_gate=False)
        self.counters.zero_speed_updates += 1
        return result

    def ranges_along(self, offsets_m: np.ndarray, names: list[str], heading_rad: float | None = None) -> np.ndarray:
        """Expected wall ranges [K, B] of mounts `names` from the belief mean moved along the track by each of
        offsets_m [K] (d kept; the world heading kept, `heading_error_at`, or the heading error `heading_rad`),
        against every wall: the offsets may reach past the walls `walls_seen` keeps."""
        z = np.repeat(self.x[None, :], len(offsets_m), axis=0)
        z[:, 0] = wrap_s(self.arrays, z[:, 0] + np.asarray(offsets_m, dtype=np.float64))
        z[:, 2] = self.heading_error_at(z[:, 0]) if heading_rad is None else heading_rad
        return estimation.hx_ranges(z, self.arrays, self.walls, tuple(self.mounts[n] for n in names),
                                    self.rays_per_beam)

    def heading_error_at(self, s_m: np.ndarray) -> np.ndarray:
        """The heading error relative to the lane at along-track positions s_m of a car whose world heading is the
        belief's: what a belief that ran on along the track while the car stood still (a dead motor: the gyro saw
        no turn) has at the place the car really is. Keeping the lane-relative error instead would turn the car
        by the lane's heading change between the two places (a tenth of a radian or more across a curve)."""
        x = self.x
        _, _, here = to_world(self.arrays, x[0], x[1])
        _, _, there = to_world(self.arrays, np.asarray(s_m, dtype=np.float64), np.full(np.shape(s_m), x[1]))
        return wrap_angle(x[2] + here - there)

    def relocalise_along(self, offset_m: float, std_m: float, heading_rad: float | None = None,
                         heading_std_rad: float = 0.05) -> None:
        """Move the belief along the track by offset_m (and set its heading error to heading_rad, if given) and
        make its along-track std `std_m` (heading std at least heading_std_rad), uncorrelated with the rest:
        a position found from the ranges, not from the filter's history. Without heading_rad the world heading is
        kept (`heading_error_at`)."""
        if heading_rad is None:
            heading_rad = float(self.heading_error_at(np.array([self.x[0] + offset_m]))[0])
        x = self.add_x(self.x, np.array([offset_m, 0.0, 0.0, 0.0, 0.0]))
        P = self.P.copy()
        for i, var in ((0, std_m * std_m), (2, max(P[2, 2], heading_std_rad * heading_std_rad))):
            P[i, :] = 0.0
            P[:, i] = 0.0
            P[i, i] = var
        x[2] = wrap_angle(heading_rad)
        self._set(x, *ukf.repair(P))
        self.counters.relocalisations += 1

    def update_imu(self, accel_xy_mps2: np.ndarray, yaw_rate_radps: float, u: np.ndarray) -> GateResult:
        """IMU: body acceleration (x, y; gravity removed) and yaw rate, against `hx_imu` under command u."""
        u = np.asarray(u, dtype=np.float64)
        z = np.array([accel_xy_mps2[0], accel_xy_mps2[1], yaw_rate_radps], dtype=np.float64)
        n = self.noise
        R = np.array([n.imu_accel_std_mps2**2, n.imu_accel_std_mps2**2, n.imu_gyro_std_radps**2])
        result = self._update(z, lambda sigmas: estimation.hx_imu(sigmas, np.broadcast_to(u, sigmas.shape[:-1] + (2,)),
                                                                  self.params), R, per_component_gate=False)
        self.counters.imu_updates += int(result.used > 0)
        self.counters.imu_rejected += int(result.used == 0)
        return result

    def walls_seen(self, z: np.ndarray, margin_m: float = WALLS_MARGIN_M):
        """The wall segments within margin_m of a ray of any mount from pose z, over the sensor's whole reach
        (the ray cast's cost is linear in them). A sigma point's ray runs within |its offset in position| +
        reach x |its offset in heading| of the mean's (`expected_ranges` sets margin_m from that), so it hits
        these walls and no others. The set is reused while a pose asks no more than it covers: the pose moved by
        less than the slack (WALLS_SLACK_M) it was built with. (Until 2026-12-20 a wall was kept when its
        midpoint lay within 0.5 m of where the mean's rays hit: long straight walls and walls a sigma point's
        ray reaches past an edge were left out, and the expected ranges of 2 in 3 random testbed poses were
        wrong, by up to 4.2 m.)"""
        if self._walls_cache is not None:
            z_at, built_m, walls = self._walls_cache
            d = self.residual_x(z, z_at)
            moved = math.hypot(d[0], d[1]) + sensors.ULTRASONIC_MAX_M * abs(d[2])
            if moved + margin_m <= built_m:
                return walls
        built_m = margin_m + WALLS_SLACK_M
        x, y, heading = estimation.world_pose(z, self.arrays)
        ox, oy, ang = sensors.beam_origins(x, y, heading, tuple(self.mounts.values()))
        rays = (ang[:, None] + np.asarray(sensors.ray_offsets(self.rays_per_beam))[None, :]).ravel()
        ox, oy = np.repeat(ox, self.rays_per_beam), np.repeat(oy, self.rays_per_beam)
        reach = sensors.ULTRASONIC_MAX_M
        ray_segments = (ox[None, :], oy[None, :], (ox + reach * np.cos(rays))[None, :],
                        (oy + reach * np.sin(rays))[None, :])
        x1, y1, x2, y2 = self.walls
        near = _segments_distance((x1[:, None], y1[:, None], x2[:, None], y2[:, None]), ray_segments).min(axis=1)
        keep = near < built_m
        walls = (x1[keep], y1[keep], x2[keep], y2[keep])
        self._walls_cache = (np.array(z, dtype=np.float64), built_m, walls)
        return walls

    def expected_ranges(self, z: np.ndarray, names: list[str], cars: tuple | None = None) -> np.ndarray:
        """hx_ranges of sigma points z [N, 5] (the central one first) against the walls its beams see, and the
        footprint segments `cars` (`shared.estimation.known_car_segments`) if given."""
        mounts = tuple(self.mounts[n] for n in names)
        d = self.residual_x(z, z[0])
        margin = WALLS_MARGIN_M + float(np.max(np.hypot(d[:, 0], d[:, 1]) + sensors.ULTRASONIC_MAX_M * np.abs(d[:, 2])))
        walls = self.walls_seen(z[0], margin)
        if cars is not None:
            walls = tuple(np.concatenate([w, c]) for w, c in zip(walls, cars, strict=True))
        if walls[0].size == 0:
            return np.full((len(z), len(mounts)), sensors.ULTRASONIC_MAX_M)
        return estimation.hx_ranges(z, self.arrays, walls, mounts, self.rays_per_beam)

    def update_ranges(self, ranges_m: dict[str, float], ahead_s_m: float | None = None,
                      cars: np.ndarray | None = None) -> GateResult:
        """Ultrasonic ranges by mount name, each gated on its own, against the walls and the footprints of the
        known cars nearest to the belief (`cars` [M, 3]: their world x, y, heading from the fused beliefs; None:
        walls only), as the trainer's filter. The front beam is left out when the car ahead (at along-track
        position ahead_s_m from the fused beliefs; None: none) is nearer than the wall it would otherwise see: it
        measures that car, and the own pose comes from the own sensors (a gap update tied each car's position to
        the belief of the car ahead; in a queue the errors ran down the line, the last car's along-track belief
        1.1 m off at NEES 170)."""
        names = [n for n in ranges_m if n in self.mounts]
        if not names:
            return GateResult(0, 0, float("nan"))
        at_mean = self.expected_ranges(self.x[None, :], names)[0]
        self.expected_wall_range = dict(zip(names, at_mean.tolist(), strict=True))
        if ahead_s_m is not None and "front" in names:
            i = names.index("front")
            gap = estimation.hx_gap(self.x, ahead_s_m, self.params.length_m, self.lap_m)
            if gap < at_mean[i]:  # the beam sees the car ahead, not a wall: no news of the own pose
                names.pop(i)
                self.counters.front_on_car += 1
                if not names:
                    return GateResult(0, 0, float("nan"))
        z = np.array([ranges_m[n] for n in names], dtype=np.float64)
        R = np.full(len(names), self.noise.range_std_m**2)
        segments = None
        if cars is not None and len(cars):
            x, y, _ = estimation.world_pose(self.x, self.arrays)
            cars = np.asarray(cars, dtype=np.float64)
            segments = estimation.known_car_segments(
                np.asarray(x), np.asarray(y), cars[:, 0], cars[:, 1], cars[:, 2], np.ones(len(cars), dtype=bool),
                min(estimation.KNOWN_CARS, len(cars)), self.params.length_m, self.params.width_m)
        result = self._update(z, lambda sigmas: self.expected_ranges(sigmas, names, segments), R,
                              per_component_gate=True, max_spread=AMBIGUOUS_RANGE_STD_M)
        self.counters.range_updates += result.used
        self.counters.ranges_rejected += result.rejected
        self.counters.ranges_ambiguous += result.ambiguous
        return result
