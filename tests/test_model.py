import numpy as np
import pytest
import torch

import marlcc.trainer  # noqa: F401  registers torch with shared.xp
from marlcc.shared import model as M


def _random_states(rng, n):
    x = np.stack(
        [rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-np.pi, np.pi, n),
         rng.uniform(0, 3, n), rng.uniform(-2, 2, n)], axis=-1)
    u = np.stack([rng.uniform(0, 3, n), rng.uniform(-2, 2, n)], axis=-1)
    return x, u


@pytest.mark.parametrize("params", [M.TOY_CAR, M.FULL_SIZE_CAR], ids=["toy", "full"])
def test_numpy_and_torch_agree(rng, params):
    x, u = _random_states(rng, 1000)
    kappa = rng.uniform(-1, 1, 1000)
    for fn, args_np in [
        (M.world_derivative, (x, u, params)),
        (M.frenet_derivative, (x, u, params, kappa)),
        (lambda a, b, p: M.step_world(a, b, p, 0.05), (x, u, params)),
        (lambda a, b, p: M.limit_command(b, a[..., 3], p), (x, u, params)),
    ]:
        out_np = fn(*args_np)
        args_t = tuple(torch.as_tensor(a) if isinstance(a, np.ndarray) else a for a in args_np)
        out_t = fn(*args_t)
        assert isinstance(out_t, torch.Tensor)
        np.testing.assert_allclose(out_t.numpy(), out_np, atol=1e-6, rtol=0)


def test_torch_batched_shape_matches_single_cars(rng):
    x, u = _random_states(rng, 24)
    xb = torch.as_tensor(x).reshape(4, 6, 5)  # [batch, agents, state]
    ub = torch.as_tensor(u).reshape(4, 6, 2)
    out = M.step_world(xb, ub, M.TOY_CAR, 0.02)
    assert out.shape == (4, 6, 5)
    single = np.stack([M.step_world(x[i], u[i], M.TOY_CAR, 0.02) for i in range(24)])
    np.testing.assert_allclose(out.reshape(24, 5).numpy(), single, atol=1e-12)


def test_control_affine_form(rng):
    x, u = _random_states(rng, 200)
    full = M.world_derivative(x, u, M.TOY_CAR)
    affine = M.drift(x, M.TOY_CAR) + np.einsum("nij,nj->ni", M.input_matrix(x, M.TOY_CAR), u)
    np.testing.assert_allclose(full, affine, atol=1e-12)


def test_rk4_converges_at_fourth_order():
    x0 = np.array([0.0, 0.0, 0.3, 1.0, 0.0])
    u = np.array([2.0, 1.5])
    horizon = 1.0

    def integrate(steps):
        x = x0.copy()
        for _ in range(steps):
            x = M.step_world(x, u, M.TOY_CAR, horizon / steps)
        return x

    reference = integrate(4096)
    errors = [np.linalg.norm(integrate(n) - reference) for n in (16, 32, 64)]
    orders = [np.log2(errors[i] / errors[i + 1]) for i in range(2)]
    assert all(3.7 < o < 4.3 for o in orders), orders


def test_frenet_model_on_a_straight_equals_world_model(rng):
    # Along the x axis the track frame is the world frame: same derivative.
    x, u = _random_states(rng, 100)
    np.testing.assert_allclose(
        M.frenet_derivative(x, u, M.TOY_CAR, np.zeros(100)), M.world_derivative(x, u, M.TOY_CAR), atol=1e-12
    )


def test_limit_command_respects_actuators_and_friction(rng):
    p = M.TOY_CAR
    v = rng.uniform(0, 2.5, 500)
    u = np.stack([rng.uniform(-10, 10, 500), rng.uniform(-20, 20, 500)], axis=-1)
    out = M.limit_command(u, v, p)
    assert np.all(out[:, 0] >= 0) and np.all(out[:, 0] <= p.max_speed_mps)
    assert np.all(np.abs(out[:, 0] - v) <= p.max_accel_mps2 * p.tau_speed_s + 1e-12)
    assert np.all(np.abs(out[:, 1]) <= np.tan(p.max_steer_rad) / p.wheelbase_m + 1e-12)
    lateral = v**2 * np.abs(out[:, 1])
    assert np.all(lateral <= p.friction_mu * M.GRAVITY_MPS2 + 1e-9)


def test_randomize_draws_within_spread(rng):
    spread = M.Randomization(friction_rel=0.2, lag_rel=0.3, wheelbase_rel=0.05)
    p = M.randomize(M.TOY_CAR, rng, (8, 5), spread)
    assert p.friction_mu.shape == (8, 5)
    assert np.all(np.abs(p.friction_mu / M.TOY_CAR.friction_mu - 1) <= 0.2)
    assert np.all(np.abs(p.tau_yaw_s / M.TOY_CAR.tau_yaw_s - 1) <= 0.3)
    assert np.all(np.abs(p.wheelbase_m / M.TOY_CAR.wheelbase_m - 1) <= 0.05)
    assert p.friction_mu.std() > 0
    # Randomized params broadcast through the model.
    x = np.zeros((8, 5, 5))
    x[..., 3] = 1.0
    assert M.step_world(x, np.ones((8, 5, 2)), p, 0.05).shape == (8, 5, 5)


def test_steering_geometry_round_trip():
    k = np.linspace(-1.5, 1.5, 31)
    np.testing.assert_allclose(M.curvature_from_steering(M.steering_angle(k, 0.26), 0.26), k, atol=1e-12)
