"""The belief filter: one unscented Kalman filter for the car (numpy, unbatched) and the trainer (torch, [E, N]).

Written once against the array module (`shared.xp`): every function takes a mean [..., n] and a covariance
[..., n, n] with any leading batch shape (none on the car) and returns new ones; nothing here keeps state.
The models are `shared.estimation`'s; the state is z = [s, d, e_psi, v, r] (`shared.model`).

- Sigma points: Merwe's scaled set (filterpy's `MerweScaledSigmaPoints` with the constants in
  `shared.features`: x, then x +- rows of the upper Cholesky factor of (n + lambda) P).
- State algebra: s is circular on a closed lap and e_psi always; residuals wrap, the sigma-point mean is the
  weighted mean of the residuals about the central point, and every add re-wraps.
- Predict: the process sigma points through fx in one batched call, the unscented transform plus Q.
- Update (`update`): sigma points of the current (x, P) through hx in one call; components that are missing
  (not finite, or not `valid`) are left out exactly; with `max_spread`, a component whose predictions spread
  more than that over the sigma points is skipped as ambiguous (the model is locally discontinuous there);
  with `per_component_gate`, each component is NIS-gated on its own (chi-square 99.9 %, 1 dof); the kept set
  is then gated jointly (99.9 %, its dof) and either updates the belief or is rejected whole.
- After every step P is symmetrised and, where it has no Cholesky factor, its eigenvalues floored.

filterpy is the reference: `tests/test_shared_ukf.py` runs filterpy's `UnscentedKalmanFilter` on the same
models and sequences and holds this filter to it at 1e-9.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from marlcc.shared import features
from marlcc.shared.estimation import HEADING_INDEX
from marlcc.shared.xp import ops_for, wrap_angle

CHI2_999 = (10.828, 13.816, 16.266, 18.467, 20.515, 22.458, 24.322, 26.124)
"""99.9 % quantiles of the chi-square distribution with 1..8 degrees of freedom (the NIS gates)."""
EIGEN_FLOOR = 1e-9
"""Smallest eigenvalue a repaired covariance keeps."""


@dataclass(frozen=True)
class SigmaWeights:
    """Merwe's scaled sigma-point weights for an n-dimensional state."""

    n: int
    scale: float
    """n + lambda: the sigma points lie at +- sqrt(scale) standard deviations."""
    wm: tuple[float, ...]
    wc: tuple[float, ...]


def merwe_weights(n: int, alpha: float = features.UKF_SIGMA_ALPHA, beta: float = features.UKF_SIGMA_BETA,
                  kappa: float = features.UKF_SIGMA_KAPPA) -> SigmaWeights:
    """filterpy's `MerweScaledSigmaPoints(n, alpha, beta, kappa)` weights."""
    lam = alpha * alpha * (n + kappa) - n
    rest = 0.5 / (n + lam)
    wm0 = lam / (n + lam)
    wc0 = wm0 + 1.0 - alpha * alpha + beta
    return SigmaWeights(n, n + lam, (wm0,) + (rest,) * (2 * n), (wc0,) + (rest,) * (2 * n))


WEIGHTS = merwe_weights(5)
"""The belief state's weights (alpha 1, beta 2, kappa 0: 11 points at +- sqrt(5) sigma, centre weight 0 / 2)."""


@dataclass
class Updated:
    """Outcome of `update`: the posterior and what went into it (each with the batch shape)."""

    x: Any
    P: Any
    kept: Any
    """[..., m] bool: the components that passed the missing, ambiguity and per-component gates."""
    ambiguous: Any
    """[..., m] bool: components skipped because their prediction was ambiguous."""
    nis: Any
    """[...]: normalised innovation squared of the kept set (0 where nothing was kept)."""
    accepted: Any
    """[...] bool: the kept set passed the joint gate and updated the belief."""
    repaired: Any
    """[...] bool: P had to be repaired after the update."""

    @property
    def used(self) -> Any:
        """[..., m] bool: the components that updated the belief (kept and jointly accepted)."""
        return self.kept & self.accepted[..., None]

    @property
    def rejected(self) -> Any:
        """[...] the number of components that did not update the belief (missing ones included)."""
        return self.used.shape[-1] - ops_for(self.x).count(self.used)


def _unit(x: Any, index: int) -> Any:
    """The unit vector e_index of x's last axis, in x's array type."""
    e = [0.0] * x.shape[-1]
    e[index] = 1.0
    return ops_for(x).like(x, e)


def residual(a: Any, b: Any, lap_m: float | None) -> Any:
    """a - b for belief states: e_psi wrapped, and s wrapped to [-lap/2, lap/2) on a closed lap."""
    xp = ops_for(a)
    d = a - b
    heading = d[..., HEADING_INDEX:HEADING_INDEX + 1]
    d = d + _unit(d, HEADING_INDEX) * (wrap_angle(heading) - heading)
    if lap_m is not None:
        d = d - _unit(d, 0) * (lap_m * xp.floor(d[..., 0:1] / lap_m + 0.5))
    return d


def add(x: Any, dx: Any, lap_m: float | None) -> Any:
    """x + dx for belief states, re-wrapped (s into [0, lap) on a closed lap, e_psi into [-pi, pi))."""
    xp = ops_for(x)
    y = x + dx
    heading = y[..., HEADING_INDEX:HEADING_INDEX + 1]
    y = y + _unit(y, HEADING_INDEX) * (wrap_angle(heading) - heading)
    if lap_m is not None:
        y = y - _unit(y, 0) * (lap_m * xp.floor(y[..., 0:1] / lap_m))
    return y


def sigma_points(x: Any, P: Any, w: SigmaWeights = WEIGHTS) -> Any:
    """[..., 2n+1, n]: x, x + the rows of the upper Cholesky factor of (n + lambda) P, then x - them.

    P must be positive definite (every step here leaves it so). No wrapping: the points are raw offsets.
    """
    xp = ops_for(x)
    rows = xp.swap(xp.cholesky(w.scale * P))  # rows of L^T = columns of L (filterpy's scipy upper factor)
    centre = x[..., None, :]
    return xp.concat([centre, centre + rows, centre - rows], axis=-2)


def state_mean(points: Any, w: SigmaWeights, lap_m: float | None) -> Any:
    """Weighted mean of state sigma points [..., K, n] about the central one (circular components safe)."""
    xp = ops_for(points)
    centre = points[..., 0, :]
    return add(centre, xp.like(points, w.wm) @ residual(points, centre[..., None, :], lap_m), lap_m)


def repair(P: Any) -> tuple[Any, Any]:
    """Symmetrise P and floor its eigenvalues where it has no Cholesky factor. Returns (P, repaired [...])."""
    xp = ops_for(P)
    P = 0.5 * (P + xp.swap(P))
    ok = xp.cholesky_ok(P)
    if bool(ok.all()):
        return P, ~ok
    vals, vecs = xp.eigh(P)
    floored = (vecs * xp.maximum(vals, EIGEN_FLOOR)[..., None, :]) @ xp.swap(vecs)
    return xp.where(ok[..., None, None], P, floored), ~ok


def predict(x: Any, P: Any, fx: Callable[[Any], Any], Q: Any, lap_m: float | None,
            w: SigmaWeights = WEIGHTS) -> tuple[Any, Any, Any]:
    """Prior under the process model fx(sigma points [..., K, n]) -> [..., K, n] and noise Q. Returns
    (x, P, repaired)."""
    xp = ops_for(x)
    out = fx(sigma_points(x, P, w))
    mean = state_mean(out, w, lap_m)
    dev = residual(out, mean[..., None, :], lap_m)
    cov = xp.swap(dev * xp.like(x, w.wc)[:, None]) @ dev + Q
    P, repaired = repair(cov)
    return mean, P, repaired


def update(x: Any, P: Any, z: Any, hx: Callable[[Any], Any], r_var: Any, lap_m: float | None,
           valid: Any = None, per_component_gate: bool = False, max_spread: float = math.inf,
           joint_gate: bool = True, w: SigmaWeights = WEIGHTS) -> Updated:
    """Posterior after measurement z [..., m] (NaN: missing) with model hx(sigma points [..., K, n]) -> [..., K, m]
    and independent noise of variances r_var ([m] or [..., m]); see the module docstring for the gates."""
    xp = ops_for(x)
    wm, wc = xp.like(x, w.wm), xp.like(x, w.wc)
    pts = sigma_points(x, P, w)
    zs = hx(pts)
    m = zs.shape[-1]
    zp = wm @ zs
    dz = zs - zp[..., None, :]
    weighted = xp.swap(dz * wc[:, None])
    r_var = r_var + xp.zeros_like(zp)
    eye = xp.eye_like(x, m)
    S = weighted @ dz + r_var[..., None] * eye
    s_diag = wc @ (dz * dz) + r_var
    y = z - zp
    keep = xp.isfinite(y)
    if valid is not None:
        keep = keep & valid
    ambiguous = keep & (s_diag - r_var > max_spread * max_spread)
    keep = keep & ~ambiguous
    y = xp.where(keep, y, xp.zeros_like(y))
    if per_component_gate:
        keep = keep & (y * y <= CHI2_999[0] * s_diag)
        y = xp.where(keep, y, xp.zeros_like(y))
    both = keep[..., :, None] & keep[..., None, :]
    S_k = xp.where(both, S, eye + xp.zeros_like(S))
    S_inv = xp.inv(S_k)
    nis = (y[..., None, :] @ S_inv @ y[..., :, None])[..., 0, 0]
    count = xp.count(keep)
    accepted = count > 0
    if joint_gate:
        limit = xp.like(x, CHI2_999)[xp.maximum(count, 1) - 1]
        accepted = accepted & (nis <= limit)
    dx = residual(pts, x[..., None, :], lap_m)
    pxz = xp.swap(dx * wc[:, None]) @ dz
    pxz = xp.where(keep[..., None, :], pxz, xp.zeros_like(pxz))
    gain = pxz @ S_inv
    x_new = add(x, (gain @ y[..., None])[..., 0], lap_m)
    P_new = P - gain @ S_k @ xp.swap(gain)
    x = xp.where(accepted[..., None], x_new, x)
    P, repaired = repair(xp.where(accepted[..., None, None], P_new, P))
    return Updated(x, P, keep, ambiguous, nis, accepted, repaired)
