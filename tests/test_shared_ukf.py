"""The shared belief filter (`shared.ukf`) against filterpy, its gates, and its batched torch path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marlcc.shared import estimation, features, sensors, ukf
from marlcc.shared import track as tracks
from marlcc.shared.model import TOY_CAR

DT = 0.05
TRACK = tracks.testbed()
ARRAYS = TRACK.arrays
WALLS = estimation.wall_segments(TRACK.walls)
LAP = ARRAYS.total_length
R_IMU = np.array([0.3**2, 0.3**2, 0.02**2])
R_RANGE = np.full(5, 0.03**2)


def fx_batched(u):
    return lambda pts: estimation.fx(pts, DT, np.broadcast_to(u, pts.shape[:-1] + (2,)), TOY_CAR, ARRAYS)


def hx_imu(u):
    return lambda pts: estimation.hx_imu(pts, np.broadcast_to(u, pts.shape[:-1] + (2,)), TOY_CAR)


def hx_ranges(pts):
    return estimation.hx_ranges(pts, ARRAYS, WALLS, rays_per_beam=3)


def recorded_sequence(steps: int, seed: int):
    """A car driven on the testbed across the lap end: (command, IMU reading, ranges with dropouts and an
    obstacle reading) per step, from the true state."""
    rng = np.random.default_rng(seed)
    z = np.array([LAP - 1.0, 0.01, 0.02, 0.7, 0.0])
    out = []
    for k in range(steps):
        u = np.array([0.8 + 0.2 * math.sin(0.1 * k), 0.3 * math.sin(0.05 * k)])
        z = fx_batched(u)(z[None])[0]
        imu = hx_imu(u)(z[None])[0] + rng.normal(0.0, [0.05, 0.05, 0.005])
        ranges = hx_ranges(z[None])[0] + rng.normal(0.0, 0.01, 5) if k % 2 == 0 else None
        if ranges is not None:
            ranges[rng.random(5) < 0.1] = np.nan  # dropouts
            if k % 10 == 4:
                ranges[1] = 0.2  # something unexpected in a beam: the per-beam gate drops it
        out.append((u, imu, ranges))
    return out


def filterpy_kalman():
    """filterpy (the reference; a dev dependency: the car's own install does not have it)."""
    return pytest.importorskip("filterpy.kalman")


def filterpy_ukf(x0, P0):
    fk = filterpy_kalman()
    points = fk.MerweScaledSigmaPoints(5, alpha=features.UKF_SIGMA_ALPHA, beta=features.UKF_SIGMA_BETA,
                                    kappa=features.UKF_SIGMA_KAPPA)

    def mean_fn(sigmas, wm):
        return ukf.add(sigmas[0], wm @ ukf.residual(sigmas, sigmas[0], LAP), LAP)

    f = fk.UnscentedKalmanFilter(dim_x=5, dim_z=3, dt=DT, hx=None, fx=lambda x, dt, u: fx_batched(u)(x[None])[0],
                              points=points, x_mean_fn=mean_fn,
                              residual_x=lambda a, b: ukf.residual(a, b, LAP),
                              state_add=lambda x, dx: ukf.add(x, dx, LAP))
    f.x, f.P = x0.copy(), P0.copy()
    return f


def filterpy_update(f, z, hx, r_var, used):
    """filterpy's update on the components the shared filter used (sigma points of the current x, P)."""
    idx = np.nonzero(used)[0]
    f.sigmas_f = f.points_fn.sigma_points(f.x, f.P)
    f.update(z[idx], R=np.diag(r_var[idx]), hx=lambda s: hx(s[None])[0][idx])


def test_sigma_points_and_weights_are_filterpys():
    MerweScaledSigmaPoints = filterpy_kalman().MerweScaledSigmaPoints  # noqa: N806
    points = MerweScaledSigmaPoints(5, alpha=1.0, beta=2.0, kappa=0.0)
    np.testing.assert_array_equal(ukf.WEIGHTS.wm, points.Wm)
    np.testing.assert_array_equal(ukf.WEIGHTS.wc, points.Wc)
    rng = np.random.default_rng(1)
    a = rng.normal(size=(5, 5))
    P = a @ a.T + 0.1 * np.eye(5)
    x = rng.normal(size=5)
    np.testing.assert_allclose(ukf.sigma_points(x, P), points.sigma_points(x, P), atol=1e-12)
    other = ukf.merwe_weights(3, alpha=0.5, beta=2.0, kappa=1.0)
    ref = MerweScaledSigmaPoints(3, alpha=0.5, beta=2.0, kappa=1.0)
    np.testing.assert_allclose(other.wm, ref.Wm, atol=1e-15)
    np.testing.assert_allclose(other.wc, ref.Wc, atol=1e-15)


def test_the_shared_filter_is_filterpys_to_1e_9_on_a_recorded_sequence():
    x0 = np.array([LAP - 1.0, 0.0, 0.0, 0.7, 0.0])
    P0 = np.diag([1e-3, 1e-3, 1e-3, 1e-2, 1e-3])
    f = filterpy_ukf(x0, P0)
    x, P = x0.copy(), P0.copy()
    seen = {"wrapped": False, "beam_gated": 0, "dropouts": 0, "range_updates": 0}
    for u, imu, ranges in recorded_sequence(160, seed=7):
        Q = estimation.NOISE.process_cov(DT)
        x, P, _ = ukf.predict(x, P, fx_batched(u), Q, LAP)
        f.Q = Q
        f.predict(dt=DT, u=u)
        np.testing.assert_allclose(x, f.x, atol=1e-9)
        np.testing.assert_allclose(P, f.P, atol=1e-9)
        out = ukf.update(x, P, imu, hx_imu(u), R_IMU, LAP)
        if bool(out.accepted):
            filterpy_update(f, imu, hx_imu(u), R_IMU, out.used)
        x, P = out.x, out.P
        np.testing.assert_allclose(x, f.x, atol=1e-9)
        np.testing.assert_allclose(P, f.P, atol=1e-9)
        if ranges is not None:
            out = ukf.update(x, P, ranges, hx_ranges, R_RANGE, LAP, per_component_gate=True, max_spread=0.15)
            if bool(out.accepted):
                filterpy_update(f, ranges, hx_ranges, R_RANGE, out.used)
                seen["range_updates"] += 1
            seen["beam_gated"] += int(np.isfinite(ranges[1]) and ranges[1] == 0.2 and not out.used[1])
            seen["dropouts"] += int(np.sum(~np.isfinite(ranges)))
            x, P = out.x, out.P
            np.testing.assert_allclose(x, f.x, atol=1e-9)
            np.testing.assert_allclose(P, f.P, atol=1e-9)
        seen["wrapped"] |= x[0] < 1.0
    # The sequence exercised what it is for: the lap end, missing beams, a gated beam, many range updates.
    assert seen["wrapped"] and seen["dropouts"] > 0 and seen["beam_gated"] >= 5 and seen["range_updates"] > 50


def test_the_joint_gate_rejects_an_inconsistent_set_whole():
    x, P = np.array([1.0, 0.0, 0.0, 0.8, 0.0]), np.eye(5) * 1e-4
    zs = hx_ranges(ukf.sigma_points(x, P))
    zp = np.asarray(ukf.WEIGHTS.wm) @ zs
    sd = np.sqrt(np.asarray(ukf.WEIGHTS.wc) @ (zs - zp) ** 2 + R_RANGE)
    # Every beam 3 sigma off: each passes its own gate (9 < 10.83), the five together do not.
    z = zp + 3.0 * sd * np.array([1, -1, 1, -1, 1])
    out = ukf.update(x, P, z, hx_ranges, R_RANGE, LAP, per_component_gate=True)
    assert out.kept.all() and not out.accepted and not out.used.any()
    assert out.nis > ukf.CHI2_999[4]
    np.testing.assert_array_equal(out.x, x)
    near = ukf.update(x, P, zp + 0.5 * sd, hx_ranges, R_RANGE, LAP, per_component_gate=True)
    assert near.accepted and near.used.all() and near.nis < ukf.CHI2_999[4]
    # One beam far off is dropped by its own gate; the other four still update.
    one = zp.copy()
    one[2] += 10.0 * sd[2]
    out = ukf.update(x, P, one, hx_ranges, R_RANGE, LAP, per_component_gate=True)
    assert out.used.tolist() == [True, True, False, True, True] and int(out.rejected) == 1


def test_repair_floors_a_covariance_without_cholesky_factor():
    bad = np.diag([1e-4, 1e-4, -1e-6, 1e-4, 1e-4])
    fixed, repaired = ukf.repair(bad)
    assert repaired and np.linalg.eigvalsh(fixed).min() >= ukf.EIGEN_FLOOR * 0.999
    good = np.eye(5) * 1e-4
    same, repaired = ukf.repair(good)
    assert not repaired
    np.testing.assert_array_equal(same, good)
    batch, flags = ukf.repair(np.stack([good, bad]))
    assert flags.tolist() == [False, True]
    np.testing.assert_array_equal(batch[0], good)


def test_torch_batched_equals_numpy_per_car():
    torch = pytest.importorskip("torch")
    import marlcc.trainer.torch_ops  # noqa: F401  (registers torch with shared.xp)
    from marlcc.trainer.sim.core import torch_track_arrays

    rng = np.random.default_rng(3)
    xs = np.stack([np.array([LAP - 0.02, 0.0, 3.1, 0.8, 0.0]), np.array([2.0, 0.02, -0.05, 0.6, 0.3]),
                   np.array([5.0, -0.01, 0.1, 0.9, -0.2])])
    Ps = np.stack([np.eye(5) * v for v in (1e-4, 1e-3, 5e-4)])
    u = np.array([0.8, 0.2])
    z_imu = np.stack([hx_imu(u)(x[None])[0] + rng.normal(0, 0.05, 3) for x in xs])
    z_imu[1, 2] = np.nan
    t = {"dtype": torch.float64}
    ut = torch.tensor(u, **t)

    arrays_t = torch_track_arrays(ARRAYS, torch.device("cpu"), torch.float64)

    def fx_t(pts):
        return estimation.fx(pts, DT, ut.expand(*pts.shape[:-1], 2), TOY_CAR, arrays_t)

    xt, Pt, _ = ukf.predict(torch.tensor(xs, **t), torch.tensor(Ps, **t), fx_t, torch.tensor(
        estimation.NOISE.process_cov(DT), **t), LAP)
    out_t = ukf.update(xt, Pt, torch.tensor(z_imu, **t),
                       lambda pts: estimation.hx_imu(pts, ut.expand(*pts.shape[:-1], 2), TOY_CAR),
                       torch.tensor(R_IMU, **t), LAP)
    for i in range(3):
        x, P, _ = ukf.predict(xs[i], Ps[i], fx_batched(u), estimation.NOISE.process_cov(DT), LAP)
        out = ukf.update(x, P, z_imu[i], hx_imu(u), R_IMU, LAP)
        np.testing.assert_allclose(out_t.x[i].numpy(), out.x, atol=1e-9)
        np.testing.assert_allclose(out_t.P[i].numpy(), out.P, atol=1e-9)
        assert out_t.used[i].tolist() == out.used.tolist()


def test_known_car_segments_are_the_nearest_valid_cars_footprints():
    ox = np.array([5.0, 1.0, 2.0, 0.5])
    oy = np.zeros(4)
    oh = np.zeros(4)
    valid = np.array([True, True, True, False])  # the nearest car is not known
    x1, y1, x2, y2 = estimation.known_car_segments(np.asarray(0.0), np.asarray(0.0), ox, oy, oh, valid, 2, 0.4, 0.2)
    assert x1.shape == (8,)
    centres = sorted({round(float(c), 3) for c in 0.5 * (x1 + x2)})
    assert centres == [0.8, 1.0, 1.2, 1.8, 2.0, 2.2]  # the boxes of the cars at 1 and 2 m, not 0.5 or 5
    far = estimation.known_car_segments(np.asarray(0.0), np.asarray(0.0), ox, oy, oh, np.zeros(4, bool), 2, 0.4, 0.2)
    assert np.all(np.abs(far[0]) > 1e3)  # no known car: the slots lie where no ray reaches
    # A ray along x from the origin sees the nearer known car's rear face, 0.8 m away.
    d = sensors.cast_ranges(np.zeros(1), np.zeros(1), np.zeros(1), (x1, y1, x2, y2), 1)
    assert d[0] == pytest.approx(0.8)
