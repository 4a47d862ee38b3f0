"""The car's UKF: against a linear Kalman filter where both apply, NEES consistency, NIS gating, wrapping."""

import math

import numpy as np
import pytest

from marlcc.shared import estimation, sensors, ukf
from marlcc.shared import track as tracks
from marlcc.shared.model import TOY_CAR
from marlcc.shared.track import Segment, Track
from marlcc.vehicle.estimator import CHI2_999, BeliefEstimator

P = TOY_CAR
DT = 0.05


def straight() -> Track:
    return Track("straight", (Segment(200.0),), lane_width_m=0.6, start_xy=(0.0, 0.0))


def test_ukf_matches_linear_kalman_filter_on_the_longitudinal_channel(rng):
    # Straight road, no steering, lateral states pinned: s' = v, v' = (v_cmd - v)/tau is linear and so is
    # the IMU's a_x = (v_cmd - v)/tau; the UT is then exact and equals the KF. A front range on the car ahead
    # is no measurement of the own pose (it is left out: the belief of that car never moves this one).
    track = straight()
    noise = estimation.NoiseModel(process_std=(0.02, 1e-7, 1e-7, 0.3, 1e-7))
    z0 = np.array([1.0, 0.0, 0.0, 0.5, 0.0])
    P0 = np.diag([0.05**2, 1e-10, 1e-10, 0.1**2, 1e-10])
    ukf = BeliefEstimator(P, track, z0, P0, noise=noise)
    u = np.array([0.8, 0.0])

    def f2(x2):  # the shared process model restricted to (s, v)
        z = np.array([x2[0], 0.0, 0.0, x2[1], 0.0])
        out = estimation.fx(z, DT, u, P, track.arrays)
        return out[[0, 3]]

    c = f2(np.zeros(2))
    F = np.stack([f2(np.eye(2)[i]) - c for i in range(2)], axis=1)
    x, Pk = z0[[0, 3]].copy(), P0[np.ix_([0, 3], [0, 3])].copy()
    truth = np.array([1.0, 0.5])
    for k in range(60):
        ahead_s = 2.6 + 0.7 * k * DT  # a leader whose (fused) position is known; gap ~1.2 m < the walls' 2.1 m
        truth = f2(truth)
        ukf.predict(DT, u)
        x, Pk = F @ x + c, F @ Pk @ F.T + noise.process_cov(DT)[np.ix_([0, 3], [0, 3])]
        # IMU a_x (the UKF also gets a_y = 0 and r = 0, which inform only the pinned lateral states)
        a_x = (u[0] - truth[1]) / P.tau_speed_s + rng.normal(0, 0.05)
        res = ukf.update_imu(np.array([a_x, 0.0]), 0.0, u)
        assert res.used == 3
        H, R = np.array([[0.0, -1.0 / P.tau_speed_s]]), noise.imu_accel_std_mps2**2
        y = a_x - (u[0] / P.tau_speed_s + H @ x)
        S = H @ Pk @ H.T + R
        K = Pk @ H.T / S
        x, Pk = x + (K * y).ravel(), Pk - K @ S @ K.T
        if k % 2 == 0:  # the front beam sees the car ahead (gap ~1.2 m, the walls 2.1 m): left out, the KF unchanged
            gap = ahead_s - truth[0] - P.length_m + rng.normal(0, 0.05)
            res = ukf.update_ranges({"front": gap}, ahead_s)
            assert res.used == 0 and ukf.counters.front_on_car == k // 2 + 1
        np.testing.assert_allclose(ukf.mean[[0, 3]], x, atol=1e-6)
        np.testing.assert_allclose(ukf.cov[np.ix_([0, 3], [0, 3])], Pk, atol=1e-8)


def simulate_run(seed: int, steps: int, track: Track, noise: estimation.NoiseModel):
    """Truth from the shared model plus process noise; IMU and all ranges from the shared models plus R."""
    rng = np.random.default_rng(seed)
    walls = estimation.wall_segments(track.walls)
    z = np.array([0.3, 0.0, 0.0, 0.6, 0.0])
    P0 = np.diag([0.03**2, 0.03**2, 0.03**2, 0.05**2, 0.05**2])
    est = BeliefEstimator(P, track, z + rng.multivariate_normal(np.zeros(5), P0), P0, noise=noise)
    nees = []
    for k in range(steps):
        u = np.array([0.7, float(track.curvature_at(z[0])) - 2.0 * z[1] - 1.0 * z[2]])
        z = estimation.fx(z, DT, u, P, track.arrays) + rng.multivariate_normal(np.zeros(5), noise.process_cov(DT))
        est.predict(DT, u)
        imu = estimation.hx_imu(z, u, P) + rng.normal(0, [noise.imu_accel_std_mps2] * 2 + [noise.imu_gyro_std_radps])
        est.update_imu(imu[:2], imu[2], u)
        if k % 2 == 0:
            r = estimation.hx_ranges(z[None], track.arrays, walls, sensors.MOUNTS, 3)[0]
            r = np.clip(r + rng.normal(0, noise.range_std_m, r.shape), sensors.ULTRASONIC_MIN_M,
                        sensors.ULTRASONIC_MAX_M)
            est.update_ranges(dict(zip(sensors.MOUNT_NAMES, r, strict=True)))
        e = est.residual_x(z, est.mean)
        nees.append(float(e @ np.linalg.solve(est.cov, e)))
    return np.array(nees), est


def test_nees_is_consistent_on_simulated_data():
    runs, steps = 12, 80
    nees = np.array([simulate_run(seed, steps, tracks.testbed(), estimation.NOISE)[0] for seed in range(runs)])
    mean = nees[:, 10:].mean()
    # Average NEES of a consistent 5-state filter is 5; a filter that is overconfident (e.g. Q or R too small,
    # a wrong Jacobian-free model) gives many times that, an underconfident one far less.
    assert 3.5 < mean < 7.5, mean


def test_nees_detects_an_overconfident_filter():
    # The same data with the filter's process noise shrunk 100x: the NEES check must fail then.
    small = estimation.NoiseModel(process_std=tuple(s / 100.0 for s in estimation.NOISE.process_std))
    truth_noise = estimation.NOISE

    def run() -> float:
        rng = np.random.default_rng(3)
        track = tracks.testbed()
        z = np.array([0.3, 0.0, 0.0, 0.6, 0.0])
        est = BeliefEstimator(P, track, z, np.eye(5) * 1e-4, noise=small)
        out = []
        for _ in range(60):
            u = np.array([0.7, float(track.curvature_at(z[0])) - 2.0 * z[1] - 1.0 * z[2]])
            z = estimation.fx(z, DT, u, P, track.arrays) + rng.multivariate_normal(np.zeros(5),
                                                                                  truth_noise.process_cov(DT))
            est.predict(DT, u)
            e = est.residual_x(z, est.mean)
            out.append(float(e @ np.linalg.solve(est.cov, e)))
        return float(np.mean(out[10:]))

    assert run() > 8.0


def converged_estimator(rng):
    return simulate_run(7, 40, tracks.testbed(), estimation.NOISE)[1]


def test_nis_gate_rejects_an_outlier_beam_and_keeps_the_others(rng):
    est = converged_estimator(rng)
    z = est.mean
    expected = est.expected_ranges(z[None], list(sensors.MOUNT_NAMES))[0]
    readings = dict(zip(sensors.MOUNT_NAMES, expected, strict=True))
    readings["left"] = float(readings["left"]) - 0.25  # a hand in front of the left sensor
    before = est.mean
    res = est.update_ranges(readings)
    assert res.rejected == 1 and res.used == 4
    assert np.max(np.abs(est.residual_x(est.mean, before))) < 0.01
    assert res.nis < CHI2_999[3]


def test_nis_gate_rejects_an_imu_outlier(rng):
    est = converged_estimator(rng)
    u = np.array([0.7, 0.0])
    before = est.mean.copy()
    res = est.update_imu(np.array([0.0, 0.0]), float(before[4]) + 3.0, u)  # 3 rad/s off: a glitch
    assert res.used == 0 and res.rejected == 3 and res.nis > CHI2_999[2]
    np.testing.assert_array_equal(est.mean, before)
    ok = est.update_imu(np.asarray(estimation.hx_imu(before, u, P))[:2], float(before[4]), u)
    assert ok.used == 3


def test_missing_sensor_is_predict_only_and_covariance_stays_symmetric_pd():
    est = BeliefEstimator(P, tracks.testbed(), np.array([1.0, 0.0, 0.0, 0.8, 0.0]), np.eye(5) * 1e-4)
    u = np.array([0.8, 0.0])
    traces = []
    for _ in range(200):  # 10 s with no measurement at all
        est.predict(DT, u)
        traces.append(np.trace(est.cov))
        np.testing.assert_array_equal(est.cov, est.cov.T)
        np.linalg.cholesky(est.cov)
    assert all(b >= a for a, b in zip(traces, traces[1:], strict=False))
    assert est.counters.imu_updates == 0 and est.counters.range_updates == 0
    assert not est.is_valid(0.05)  # uncertainty grew past a tight bound: the guard would stop the car


def test_heading_and_lap_wrap_in_residuals_and_means():
    track = tracks.testbed()
    est = BeliefEstimator(P, track, np.zeros(5), np.eye(5) * 1e-4)
    lap = track.length_m
    a = np.array([lap - 0.01, 0.0, math.pi - 0.01, 0.0, 0.0])
    b = np.array([0.01, 0.0, -math.pi + 0.01, 0.0, 0.0])
    np.testing.assert_allclose(est.residual_x(b, a)[[0, 2]], [0.02, 0.02], atol=1e-12)
    w = ukf.SigmaWeights(1, 1.0, (0.5, 0.5), (0.5, 0.5))
    mean = ukf.state_mean(np.stack([a, b]), w, est.lap_m)
    assert mean[0] == pytest.approx(0.0, abs=1e-9) or mean[0] == pytest.approx(lap, abs=1e-9)
    assert abs(abs(mean[2]) - math.pi) < 1e-9  # not 0, the naive mean
    # A belief that crosses the lap end keeps a small covariance (no 16 m spread from the wrap).
    est.reset(np.array([lap - 0.02, 0.0, 0.0, 0.8, 0.0]), np.eye(5) * 1e-4)
    for _ in range(5):
        est.predict(DT, np.array([0.8, 0.0]))
    assert est.mean[0] < 1.0 and est.std()[0] < 0.05


def test_an_ambiguous_beam_is_skipped_not_fused():
    # Sigma points disagree about what a beam sees (a wall for some, an opening for others): the reading
    # would drag the belief towards whichever half matches, and the wide spread would let anything pass.
    est = BeliefEstimator(P, tracks.testbed(), np.array([1.0, 0.0, 0.0, 0.8, 0.0]), np.eye(5) * 1e-3)
    k = len(ukf.sigma_points(est.x, est.P))
    sharp = np.full(k, 0.50) + 0.001 * np.arange(k)
    bimodal = np.where(np.arange(k) % 2 == 0, 0.6, 4.5)
    before = est.mean
    res = est._update(np.array([0.5, 0.6]), lambda sigmas: np.stack([sharp, bimodal], axis=1), np.full(2, 0.03**2),
                      per_component_gate=True, max_spread=0.15)
    assert res.used == 1 and res.rejected == 1 and res.ambiguous == 1
    assert np.max(np.abs(est.residual_x(est.mean, before))) < 0.05
