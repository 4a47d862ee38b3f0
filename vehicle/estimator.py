"""The car's own-state belief: a filterpy unscented Kalman filter over z = [s, d, e_psi, v, r].

Models come from `shared.estimation` (the trainer's batched filter uses the same ones): `fx` in the
prediction (driven by the command last applied), `hx_imu` for the IMU, `hx_ranges` for the ultrasonic
ranges to the walls; the front range is left out when the belief of the car ahead says it is that car the
front sensor sees (`hx_gap`: the own pose is never taken from a peer's belief). Specifics of the car's filter:

- s (on a closed track) and e_psi are circular: residuals wrap, sigma-point means are taken as the
  weighted mean of residuals about the central point, and the state is re-wrapped after every add.
- Sigma points are propagated and measured as one batch (the shared models are array-generic), and
  regenerated before every update, so sequential updates (IMU, then ranges) are correct.
- Every update is NIS-gated (chi-square 99.9 %): a range beam is gated on its own first (a beam that
  sees an unexpected obstacle is dropped, the others still update), then the kept set jointly. A beam
  whose prediction is ambiguous (sigma points disagree by more than AMBIGUOUS_RANGE_STD_M: it grazes an
  edge or an opening) is skipped before gating.
- After every step P is symmetrised and, if a Cholesky factorisation fails, its eigenvalues floored.
- A sensor that has nothing this tick is simply not updated: predict only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from marlcc.shared import estimation, sensors
from marlcc.shared import features as shared_features
from marlcc.shared.model import VehicleParams
from marlcc.shared.track import Track, to_world, wrap_s
from marlcc.shared.xp import wrap_angle

STATE_DIM = 5
CHI2_999 = (10.828, 13.816, 16.266, 18.467, 20.515, 22.458, 24.322, 26.124)
"""99.9 % quantiles of the chi-square distribution with 1..8 degrees of freedom (the NIS gates)."""
EIGEN_FLOOR = 1e-9
AMBIGUOUS_RANGE_STD_M = 0.15
"""A beam whose predicted range spreads more than this over the sigma points is not used (see `_update`)."""
ZERO_SPEED_STD = 0.01
"""1-sigma of the zero-speed pseudo-measurement (m/s for the speed, rad/s for the yaw rate)."""
WALLS_REUSE_M = 0.15
WALLS_REUSE_RAD = 0.05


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


def _nearest_pd(P: np.ndarray) -> tuple[np.ndarray, bool]:
    """Symmetrise; floor the eigenvalues if not positive definite. Returns (P, repaired)."""
    P = 0.5 * (P + P.T)
    try:
        np.linalg.cholesky(P)
        return P, False
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(P)
        return (V * np.maximum(w, EIGEN_FLOOR)) @ V.T, True


class _BatchedUKF(UnscentedKalmanFilter):
    """filterpy's UKF with the process sigma points propagated in one call of the array-generic fx."""

    def compute_process_sigmas(self, dt, fx=None, **fx_args):
        sigmas = self.points_fn.sigma_points(self.x, self.P)
        self.sigmas_f = (fx or self.fx)(sigmas, dt, **fx_args)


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
        self.walls = estimation.wall_segments(track.walls)
        self.noise = noise
        self.mounts = {m.name: m for m in mounts}
        self.rays_per_beam = rays_per_beam
        self.counters = EstimatorCounters()
        self._walls_cache: tuple[np.ndarray, tuple] | None = None
        self._fresh_sigmas: np.ndarray | None = None
        self.expected_wall_range: dict[str, float] = {}
        """Mount -> range the walls alone give at the belief of the latest range update (the guard's reference)."""
        points = MerweScaledSigmaPoints(STATE_DIM, alpha=shared_features.UKF_SIGMA_ALPHA,
                                        beta=shared_features.UKF_SIGMA_BETA, kappa=shared_features.UKF_SIGMA_KAPPA)
        self.ukf = _BatchedUKF(
            dim_x=STATE_DIM, dim_z=1, dt=0.05, hx=None, fx=self._fx, points=points,
            x_mean_fn=self.mean_x, residual_x=self.residual_x, state_add=self.add_x,
        )
        self.reset(z0, P0)

    # ------------------------------------------------------------------ circular state algebra
    def residual_x(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = np.array(a, dtype=np.float64) - b
        if self.arrays.closed:
            lap = self.arrays.total_length
            d[..., 0] = d[..., 0] - lap * np.round(d[..., 0] / lap)
        d[..., 2] = wrap_angle(d[..., 2])
        return d

    def add_x(self, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
        y = np.array(x, dtype=np.float64) + dx
        y[..., 0] = wrap_s(self.arrays, y[..., 0])
        y[..., 2] = wrap_angle(y[..., 2])
        return y

    def mean_x(self, sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
        """Weighted mean of sigma points, angle- and lap-aware (about the central point)."""
        ref = sigmas[0]
        return self.add_x(ref, Wm @ self.residual_x(sigmas, ref))

    def _fx(self, sigmas: np.ndarray, dt: float, u: np.ndarray) -> np.ndarray:
        return estimation.fx(sigmas, dt, np.broadcast_to(u, sigmas.shape[:-1] + (2,)), self.params, self.arrays)

    def _unscented(self, sigmas, Wm, Wc, noise_cov, mean_fn=None, residual_fn=None):
        """Batched unscented transform (filterpy's signature)."""
        mean = mean_fn(sigmas, Wm) if mean_fn is not None else Wm @ sigmas
        dev = residual_fn(sigmas, mean) if residual_fn is not None else sigmas - mean
        return mean, (dev * Wc[:, None]).T @ dev + noise_cov

    # ------------------------------------------------------------------ state
    def reset(self, z0: np.ndarray, P0: np.ndarray) -> None:
        self.ukf.x = self.add_x(np.asarray(z0, dtype=np.float64), 0.0)
        self.ukf.P, _ = _nearest_pd(np.asarray(P0, dtype=np.float64))
        self._fresh_sigmas = None

    @property
    def mean(self) -> np.ndarray:
        return self.ukf.x.copy()

    @property
    def cov(self) -> np.ndarray:
        return self.ukf.P.copy()

    def std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.ukf.P))

    def is_valid(self, max_position_std_m: float) -> bool:
        """Finite, and along/cross-track std within the bound."""
        x, P = self.ukf.x, self.ukf.P
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            return False
        return bool(np.sqrt(P[0, 0]) <= max_position_std_m and np.sqrt(P[1, 1]) <= max_position_std_m)

    def _repair(self) -> None:
        self.ukf.P, repaired = _nearest_pd(self.ukf.P)
        self.counters.pd_repairs += int(repaired)

    # ------------------------------------------------------------------ steps
    def predict(self, dt: float, u: np.ndarray) -> None:
        """Advance by dt under the command applied over it (zero-order hold)."""
        if dt <= 0:
            return
        self.ukf.Q = self.noise.process_cov(dt)
        self.ukf.predict(dt=dt, UT=self._unscented, u=np.asarray(u, dtype=np.float64))
        self._repair()
        self._fresh_sigmas = self.ukf.sigmas_f  # filterpy drew them from the predicted x, P
        self.counters.predicts += 1

    def _update(self, z: np.ndarray, sigmas_h: np.ndarray, sigmas: np.ndarray, R_diag: np.ndarray,
                per_component_gate: bool, max_spread: float = np.inf) -> GateResult:
        """Gated UKF update from measurement sigma points [N, m] (components independent, diagonal R).

        A component whose sigma-point predictions spread by more than `max_spread` (1 sigma) is skipped as
        ambiguous: there the measurement function is locally discontinuous (a beam that hits a wall from
        some sigma points and passes through an opening from others), the Gaussian update would pull the
        belief towards whichever sigma points happen to match, and the wide S would let any reading pass.
        """
        Wm, Wc = self.ukf.Wm, self.ukf.Wc
        zp, S = self._unscented(sigmas_h, Wm, Wc, np.diag(R_diag))
        y = z - zp
        keep = np.isfinite(y)
        ambiguous = keep & (np.diag(S) - R_diag > max_spread * max_spread)
        keep &= ~ambiguous
        if per_component_gate:
            keep &= y * y <= CHI2_999[0] * np.diag(S)
        if not keep.any():
            return GateResult(0, len(z), float("nan"), int(ambiguous.sum()))
        idx = np.nonzero(keep)[0]
        S_k, y_k = S[np.ix_(idx, idx)], y[idx]
        S_inv = np.linalg.inv(S_k)
        nis = float(y_k @ S_inv @ y_k)
        if nis > CHI2_999[len(idx) - 1]:
            return GateResult(0, len(z), nis, int(ambiguous.sum()))
        dx = self.residual_x(sigmas, self.ukf.x)
        dz = sigmas_h[:, idx] - zp[idx]
        Pxz = (dx * Wc[:, None]).T @ dz
        K = Pxz @ S_inv
        self.ukf.x = self.add_x(self.ukf.x, K @ y_k)
        self.ukf.P = self.ukf.P - K @ S_k @ K.T
        self._repair()
        self._fresh_sigmas = None
        return GateResult(len(idx), len(z) - len(idx), nis, int(ambiguous.sum()))

    def _sigma_points(self) -> np.ndarray:
        """Sigma points of the current x, P (those of the prediction if no update came since)."""
        sigmas, self._fresh_sigmas = self._fresh_sigmas, None
        return sigmas if sigmas is not None else self.ukf.points_fn.sigma_points(self.ukf.x, self.ukf.P)

    def inflate_speed(self, var_mps2: float) -> None:
        """Add var to the speed variance (the command is not known to have reached the motor)."""
        self.ukf.P[3, 3] += var_mps2
        self._fresh_sigmas = None

    def update_zero_speed(self, std_mps: float = ZERO_SPEED_STD) -> GateResult:
        """Zero-speed pseudo-measurement: speed and yaw rate are 0 (a stopped car; ungated, it is not a sensor)."""
        sigmas = self._sigma_points()
        sigmas_h = sigmas[:, 3:5]
        R = np.full(2, std_mps**2)
        Wm, Wc = self.ukf.Wm, self.ukf.Wc
        zp, S = self._unscented(sigmas_h, Wm, Wc, np.diag(R))
        dx = self.residual_x(sigmas, self.ukf.x)
        K = ((dx * Wc[:, None]).T @ (sigmas_h - zp)) @ np.linalg.inv(S)
        y = -zp
        self.ukf.x = self.add_x(self.ukf.x, K @ y)
        self.ukf.P = self.ukf.P - K @ S @ K.T
        self._repair()
        self._fresh_sigmas = None
        self.counters.zero_speed_updates += 1
        return GateResult(2, 0, float(y @ np.linalg.solve(S, y)))

    def ranges_along(self, offsets_m: np.ndarray, names: list[str], heading_rad: float | None = None) -> np.ndarray:
        """Expected wall ranges [K, B] of mounts `names` from the belief mean moved along the track by each of
        offsets_m [K] (d kept; the world heading kept, `heading_error_at`, or the heading error `heading_rad`),
        against every wall: the offsets may reach past the walls `walls_seen` keeps."""
        z = np.repeat(self.ukf.x[None, :], len(offsets_m), axis=0)
        z[:, 0] = wrap_s(self.arrays, z[:, 0] + np.asarray(offsets_m, dtype=np.float64))
        z[:, 2] = self.heading_error_at(z[:, 0]) if heading_rad is None else heading_rad
        return estimation.hx_ranges(z, self.arrays, self.walls, tuple(self.mounts[n] for n in names),
                                    self.rays_per_beam)

    def heading_error_at(self, s_m: np.ndarray) -> np.ndarray:
        """The heading error relative to the lane at along-track positions s_m of a car whose world heading is the
        belief's: what a belief that ran on along the track while the car stood still (a dead motor: the gyro saw
        no turn) has at the place the car really is. Keeping the lane-relative error instead would turn the car
        by the lane's heading change between the two places (a tenth of a radian or more across a curve)."""
        x = self.ukf.x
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
            heading_rad = float(self.heading_error_at(np.array([self.ukf.x[0] + offset_m]))[0])
        self.ukf.x = self.add_x(self.ukf.x, np.array([offset_m, 0.0, 0.0, 0.0, 0.0]))
        P = self.ukf.P.copy()
        for i, var in ((0, std_m * std_m), (2, max(P[2, 2], heading_std_rad * heading_std_rad))):
            P[i, :] = 0.0
            P[:, i] = 0.0
            P[i, i] = var
        self.ukf.x[2] = wrap_angle(heading_rad)
        self.ukf.P = P
        self._repair()
        self._fresh_sigmas = None
        self.counters.relocalisations += 1

    def update_imu(self, accel_xy_mps2: np.ndarray, yaw_rate_radps: float, u: np.ndarray) -> GateResult:
        """IMU: body acceleration (x, y; gravity removed) and yaw rate, against `hx_imu` under command u."""
        sigmas = self._sigma_points()
        sigmas_h = estimation.hx_imu(sigmas, np.broadcast_to(np.asarray(u, float), (len(sigmas), 2)), self.params)
        z = np.array([accel_xy_mps2[0], accel_xy_mps2[1], yaw_rate_radps], dtype=np.float64)
        n = self.noise
        R = np.array([n.imu_accel_std_mps2**2, n.imu_accel_std_mps2**2, n.imu_gyro_std_radps**2])
        result = self._update(z, sigmas_h, sigmas, R, per_component_gate=False)
        self.counters.imu_updates += int(result.used > 0)
        self.counters.imu_rejected += int(result.used == 0)
        return result

    def walls_seen(self, z: np.ndarray, margin_m: float = 0.5):
        """The wall segments near where the beams of every mount from pose z hit (the ray cast's cost is
        linear in them).

        Sigma points lie within about one std of the mean, so their rays hit these segments or their
        neighbours; `margin_m` keeps the neighbours. The set is reused while the pose stays within
        WALLS_REUSE_M / WALLS_REUSE_RAD of the pose it was found at (hit points move less than the margin).
        """
        if self._walls_cache is not None:
            z_at, walls = self._walls_cache
            d = self.residual_x(z, z_at)
            if abs(d[0]) < WALLS_REUSE_M and abs(d[1]) < WALLS_REUSE_M and abs(d[2]) < WALLS_REUSE_RAD:
                return walls
        x, y, heading = estimation.world_pose(z, self.arrays)
        ox, oy, ang = sensors.beam_origins(x, y, heading, tuple(self.mounts.values()))
        dist = sensors.cast_ranges(ox, oy, ang, self.walls, self.rays_per_beam)
        hit = dist < sensors.ULTRASONIC_MAX_M
        hx, hy = (ox + dist * np.cos(ang))[hit], (oy + dist * np.sin(ang))[hit]
        x1, y1, x2, y2 = self.walls
        mx, my = 0.5 * (x1 + x2), 0.5 * (y1 + y2)
        near = np.any(np.hypot(mx[:, None] - hx, my[:, None] - hy) < margin_m, axis=1) if hx.size else mx < -np.inf
        walls = (x1[near], y1[near], x2[near], y2[near])
        self._walls_cache = (np.array(z, dtype=np.float64), walls)
        return walls

    def expected_ranges(self, z: np.ndarray, names: list[str]) -> np.ndarray:
        """hx_ranges of sigma points z [N, 5] (the central one first) against the walls its beams see."""
        mounts = tuple(self.mounts[n] for n in names)
        walls = self.walls_seen(z[0])
        if walls[0].size == 0:
            return np.full((len(z), len(mounts)), sensors.ULTRASONIC_MAX_M)
        return estimation.hx_ranges(z, self.arrays, walls, mounts, self.rays_per_beam)

    def update_ranges(self, ranges_m: dict[str, float], ahead_s_m: float | None = None) -> GateResult:
        """Ultrasonic ranges by mount name, each gated on its own. The front beam is left out when the car ahead
        (at along-track position ahead_s_m from the fused beliefs; None: none) is nearer than the wall it would
        otherwise see: it measures that car, and the own pose comes from the own
        sensors (a gap update tied each car's position to the belief of the car ahead; in a queue the errors ran
        down the line, the last car's along-track belief 1.1 m off at NEES 170)."""
        names = [n for n in ranges_m if n in self.mounts]
        if not names:
            return GateResult(0, 0, float("nan"))
        sigmas = self._sigma_points()
        sigmas_h = self.expected_ranges(sigmas, names)
        self.expected_wall_range = dict(zip(names, sigmas_h[0].tolist(), strict=True))
        R = np.full(len(names), self.noise.range_std_m**2)
        if ahead_s_m is not None and "front" in names:
            i = names.index("front")
            lap = self.arrays.total_length if self.arrays.closed else None
            gap = estimation.hx_gap(sigmas[:1], ahead_s_m, self.params.length_m, lap)
            if gap[0] < sigmas_h[0, i]:  # the beam sees the car ahead, not a wall: no news of the own pose
                names.pop(i)
                sigmas_h = np.delete(sigmas_h, i, axis=1)
                R = np.delete(R, i)
                self.counters.front_on_car += 1
                if not names:
                    return GateResult(0, 0, float("nan"))
        z = np.array([ranges_m[n] for n in names], dtype=np.float64)
        result = self._update(z, sigmas_h, sigmas, R, per_component_gate=True, max_spread=AMBIGUOUS_RANGE_STD_M)
        self.counters.range_updates += result.used
        self.counters.ranges_rejected += result.rejected
        self.counters.ranges_ambiguous += result.ambiguous
        return result
