import numpy as np
import pytest
import torch
from scipy.stats import chi2

import marlcc.trainer  # noqa: F401
from marlcc.shared import estimation
from marlcc.shared.estimation import NOISE
from marlcc.trainer.scenarios import testbed as testbed_scenario
from marlcc.trainer.sim import belief_filter as bf
from marlcc.trainer.sim.core import RouteMap
from marlcc.trainer.sim.env import FleetEnv, SimConfig
from marlcc.trainer.sim.sensing import WallIndex, mounts_for, scenario_walls

pytestmark = pytest.mark.usefixtures("one_torch_thread")


RUNS, STEPS, DT = 32, 150, 0.05


def _nees(use_ranges: bool, q_scale: float = 1.0, exact: bool = True) -> float:
    """Average NEES over RUNS cars driving the testbed on the nominal model, with the filter's own noise."""
    torch.manual_seed(0)
    sc = testbed_scenario.Testbed()
    dev = torch.device("cpu")
    routes = RouteMap(sc, dev)
    walls = scenario_walls(sc)
    mounts = mounts_for(sc.vehicle)
    index = WallIndex(sc, walls, mounts, dev)
    p, lap = sc.vehicle, routes.lap_m
    route = torch.zeros(RUNS, 1, dtype=torch.long)
    std0 = torch.tensor([0.05, 0.02, 0.02, 0.05, 0.02])
    z = torch.zeros(RUNS, 1, 5)
    z[..., 0] = torch.rand(RUNS, 1) * lap
    z[..., 3] = 0.8
    b = bf.Belief(z + std0 * torch.randn(RUNS, 1, 5), torch.diag_embed((std0 ** 2).expand(RUNS, 1, 5)).clone())
    q_chol = torch.linalg.cholesky(torch.as_tensor(NOISE.process_cov(DT), dtype=torch.float32))
    imu_var = bf.imu_variance(NOISE, dev)
    nees = []
    for k in range(STEPS):
        kappa = routes.curvature(z[..., 0], route)
        u = torch.stack([torch.full_like(kappa, 0.8), kappa - 2.0 * z[..., 1] - 1.0 * z[..., 2]], -1)
        z = estimation.fx(z, DT, u, p, routes.arrays) + (q_chol @ torch.randn(RUNS, 1, 5, 1)).squeeze(-1)
        b = bf.predict(b, u, DT, p, routes, route, noise=NOISE if q_scale == 1.0 else
                          estimation.NoiseModel(process_std=tuple(q_scale * s for s in NOISE.process_std)))
        imu = estimation.hx_imu(z, u, p) + torch.randn(RUNS, 1, 3) * imu_var.sqrt()
        b, _ = bf.update(b, imu, bf.imu_model(u, p), imu_var, lap)
        if use_ranges and k % 2 == 0:
            clean = estimation.hx_ranges(z, routes.arrays, index.candidates(z[..., 0], route), mounts, 3)
            meas = clean + NOISE.range_std_m * torch.randn_like(clean)
            cand = index.candidates(b.mean[..., 0], route)
            if exact:
                hx = bf.full_range_model(routes, route, cand, mounts, 3)
            else:
                hx = bf.range_model(routes, route, *bf.associate(b.mean, routes, route, cand, mounts, 3)[:2], mounts, 3)
            b, _ = bf.update(b, meas, hx, torch.full_like(meas, NOISE.range_std_m ** 2), lap, valid=clean < 4.49,
                             per_component_gate=True, max_spread=estimation.AMBIGUOUS_RANGE_STD_M)
        err = b.mean - z
        err[..., 0] = torch.remainder(err[..., 0] + lap / 2, lap) - lap / 2
        err[..., 2] = torch.remainder(err[..., 2] + np.pi, 2 * np.pi) - np.pi
        nees.append((err.unsqueeze(-2) @ torch.linalg.solve(b.cov, err.unsqueeze(-1))).squeeze().mean().item())
    return float(np.mean(nees[10:]))


BOUNDS = (chi2.ppf(0.025, RUNS * 5) / RUNS, chi2.ppf(0.975, RUNS * 5) / RUNS)


@pytest.mark.parametrize("use_ranges", [False, True], ids=["imu", "imu+ranges"])
def test_filter_is_consistent_on_the_nominal_model(use_ranges):
    nees = _nees(use_ranges)
    assert BOUNDS[0] <= nees <= BOUNDS[1], (nees, BOUNDS)


def test_associated_range_model_is_nearly_consistent():
    """The fast data-associated range model (the env's default) is somewhat overconfident: bounded here."""
    assert BOUNDS[0] <= _nees(True, exact=False) <= 1.25 * BOUNDS[1]


def test_associated_range_model_equals_hx_ranges_near_the_mean(rng):
    sc = testbed_scenario.Testbed()
    dev = torch.device("cpu")
    routes, walls, mounts = RouteMap(sc, dev), scenario_walls(sc), mounts_for(sc.vehicle)
    index = WallIndex(sc, walls, mounts, dev)
    n = 500
    route = torch.zeros(n, 1, dtype=torch.long)
    z = torch.zeros(n, 1, 5)
    z[..., 0] = torch.as_tensor(rng.uniform(0, routes.lap_m, (n, 1)), dtype=torch.float32)
    z[..., 1] = torch.as_tensor(rng.normal(0, 0.05, (n, 1)), dtype=torch.float32)
    z[..., 2] = torch.as_tensor(rng.normal(0, 0.1, (n, 1)), dtype=torch.float32)
    cand = index.candidates(z[..., 0], route)
    fast = bf.range_model(routes, route, *bf.associate(z, routes, route, cand, mounts, 3)[:2], mounts, 3)
    exact = bf.full_range_model(routes, route, cand, mounts, 3)
    nudged = z + torch.tensor([0.05, 0.0, 0.03, 0.0, 0.0])  # ~ the sigma-point spread
    torch.testing.assert_close(fast(z.unsqueeze(-2)), exact(z.unsqueeze(-2)), atol=1e-4, rtol=0)
    close = (fast(nudged.unsqueeze(-2)) - exact(nudged.unsqueeze(-2))).abs() < 5e-3
    assert close.float().mean().item() > 0.95


def test_nees_detects_a_wrong_process_noise():
    assert _nees(False, q_scale=0.2) > BOUNDS[1]


def test_env_beliefs_track_the_truth_and_no_belief_mode_runs():
    env = FleetEnv("testbed", SimConfig(num_envs=8, seed=2), human_fraction=0.0)
    lap = env.routes.lap_m
    errs = []
    for _ in range(120):
        env.step(env.default_actions() * 0)
        e = env.state.mean - env.state.z
        e[..., 0] = torch.remainder(e[..., 0] + lap / 2, lap) - lap / 2
        errs.append(e[env.state.t > 20])
    rms = torch.cat(errs).pow(2).mean(0).sqrt()
    assert (rms < torch.tensor([0.1, 0.03, 0.06, 0.03, 0.03])).all(), rms
    raw = FleetEnv("testbed", SimConfig(num_envs=2, seed=2, belief=False))
    for _ in range(10):
        res = raw.step(raw.default_actions())
    assert torch.isfinite(res.obs).all()
    assert (raw.state.cov == 0).all()
