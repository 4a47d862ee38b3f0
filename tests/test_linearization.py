import numpy as np
import pytest

from marlcc.shared import linearization as FL
from marlcc.shared import model as M
from marlcc.shared import track as T

P = M.TOY_CAR


def _states(rng, n, v_low=0.3):
    return np.stack([rng.uniform(0, 5, n), rng.uniform(-0.2, 0.2, n), rng.uniform(-0.5, 0.5, n),
                     rng.uniform(v_low, 2.0, n), rng.uniform(-1.5, 1.5, n)], axis=-1)


def _jacobian(fn, z, eps=1e-6):
    cols = []
    for i in range(z.shape[-1]):
        dz = np.zeros_like(z)
        dz[..., i] = eps
        cols.append((fn(z + dz) - fn(z - dz)) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("kappa", [0.0, 0.8, -0.8])
def test_alpha_beta_match_finite_difference_lie_derivatives(rng, kappa):
    z = _states(rng, 200)
    k = np.full(200, kappa)
    # h(z) = (s, d), so L_f h = f(z)[:2] and the Lie derivatives come from its Jacobian.
    lf_h = lambda zz: M.frenet_derivative(zz, np.zeros(zz.shape[:-1] + (2,)), P, k)[..., :2]  # noqa: E731
    jac = _jacobian(lf_h, z)
    f = M.frenet_derivative(z, np.zeros((200, 2)), P, k)
    g = np.stack([M.frenet_derivative(z, np.tile(e, (200, 1)), P, k) - f for e in np.eye(2)], axis=-1)
    alpha_fd = np.einsum("nij,nj->ni", jac, f)
    beta_fd = np.einsum("nij,njk->nik", jac, g)
    alpha, beta = FL.alpha_beta(z, P, k)
    np.testing.assert_allclose(alpha, alpha_fd, atol=1e-6)
    np.testing.assert_allclose(beta, beta_fd, atol=1e-6)


@pytest.mark.parametrize("kappa", [0.0, 0.8, -0.8])
def test_closed_loop_reproduces_virtual_control(rng, kappa):
    z = _states(rng, 200)
    k = np.full(200, kappa)
    nu = rng.uniform(-2, 2, (200, 2))
    u, singular = FL.virtual_to_command(nu, z, P, k)
    assert not singular.any()
    # The outputs' actual second derivative under the model with u applied (finite differences).
    lf_h = lambda zz: M.frenet_derivative(zz, u, P, k)[..., :2]  # noqa: E731
    y_ddot = np.einsum("nij,nj->ni", _jacobian(lf_h, z), M.frenet_derivative(z, u, P, k))
    np.testing.assert_allclose(y_ddot, nu, atol=1e-6)
    np.testing.assert_allclose(FL.output_acceleration(z, u, P, k), nu, atol=1e-9)


def test_frenet_outputs_match_world_model_through_the_track():
    # Independent check of the track-frame maths: world model + projection onto a real arc.
    track = T.ring(circumference_m=2 * np.pi * 3.0, lane_width_m=1.0)
    rng = np.random.default_rng(7)
    for _ in range(20):
        s, d, e = rng.uniform(0, 10), rng.uniform(-0.3, 0.3), rng.uniform(-0.4, 0.4)
        v, r = rng.uniform(0.5, 2), rng.uniform(-1, 1)
        px, py, heading = track.to_world(np.array([s]), np.array([d]))
        x = np.array([px[0], py[0], heading[0] + e, v, r])
        z = np.array([s, d, e, v, r])
        nu = rng.uniform(-1, 1, 2)
        u, _ = FL.virtual_to_command(nu, z, P, 1.0 / 3.0)
        h = lambda xx: np.array(track.to_track(xx[0], xx[1])[:2]).ravel()  # noqa: E731
        lf_h = lambda xx: _jacobian(h, xx, 1e-5) @ M.world_derivative(xx, u, P)  # noqa: E731
        y_ddot = _jacobian(lf_h, x, 1e-4) @ M.world_derivative(x, u, P)
        np.testing.assert_allclose(y_ddot, nu, atol=2e-4)


def test_near_zero_speed_command_is_bounded_and_finite(rng):
    z = _states(rng, 500, v_low=0.0)
    z[:, 3] = rng.uniform(0.0, 1e-3, 500)
    z[:10, 3] = 0.0
    nu = rng.uniform(-5, 5, (500, 2))
    u_raw, singular = FL.virtual_to_command(nu, z, P, np.full(500, 0.8))
    assert singular.all() and np.all(np.isfinite(u_raw))
    u = FL.command_from_virtual(nu, z, P, np.full(500, 0.8))
    assert np.all(np.isfinite(u))
    assert np.all(np.abs(u[:, 1]) <= np.tan(P.max_steer_rad) / P.wheelbase_m + 1e-12)
    assert np.all((u[:, 0] >= 0) & (u[:, 0] <= P.max_speed_mps))
