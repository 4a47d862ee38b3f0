"""Fleet metrics as pure functions over arrays (numpy): one definition for `marlcc-train evaluate` and the
HIL report, so a simulated and an emulated run compare figure for figure.

Arrays are time-major with cars last: `s [T, N]` along-track positions on one closed path, `speed [T, N]`,
`d [T, N]` lateral offsets; any leading batch dimensions before T are allowed where noted. Units SI;
the HIL report converts lane deviation to cm. NaN marks "not defined here" (e.g. headway at rest) and
every summary ignores NaN.

Definitions:
- gap: bumper-to-bumper distance along the path to the nearest car ahead, `ds - length`.
- time headway: gap / speed where speed > `min_speed`.
- spacing error: gap - (standstill + headway * speed), the constant time-gap policy of the CACC baseline.
- following: gap below 3 desired gaps (beyond it a car is cruising, not following; the reward's follow range).
- string stability gain: for each follower in platoon order, ||e_follower||_2 / ||e_predecessor||_2 of
  the spacing error over the run; the platoon is string stable when the largest gain is <= 1. On a closed
  path the platoon starts at `platoon_leader` (the car with the largest mean gap) and the errors are
  taken where the cars follow.
- lane deviation: |d|, mean and max.
- crossing conflict: two cars inside the zone of one conflict point at once, one on each pass; counted
  per onset.
- belief error: belief mean minus truth in the track frame [s, d, e_psi, v, r], s and e_psi wrapped;
  NEES = e^T P^-1 e (chi-square with 5 dof when the filter is consistent).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import numpy as np

NEES_DOF = 5
NEES_CHI2_95 = 11.0705
"""95 % quantile of chi-square with 5 degrees of freedom (a consistent filter's NEES is below it 95 % of the time)."""


def wrap_to_half_lap(ds: np.ndarray, lap_m: float) -> np.ndarray:
    """Along-track differences wrapped into [-lap/2, lap/2)."""
    return (ds + 0.5 * lap_m) % lap_m - 0.5 * lap_m


def wrap_angle(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def gaps_ahead(s: np.ndarray, lap_m: float, length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(gap [..., N], index of the car ahead [..., N]) on one closed path; gap NaN for a lone car."""
    s = np.asarray(s, dtype=np.float64)
    n = s.shape[-1]
    ds = (s[..., None, :] - s[..., :, None]) % lap_m  # [..., i, j] distance from i forward to j
    eye = np.eye(n, dtype=bool)
    ds = np.where(eye, np.inf, ds)
    ahead = np.argmin(ds, axis=-1)
    gap = np.take_along_axis(ds, ahead[..., None], axis=-1)[..., 0] - length_m
    return np.where(np.isfinite(gap), gap, np.nan), ahead


def time_headway(gap: np.ndarray, speed: np.ndarray, min_speed_mps: float = 0.1) -> np.ndarray:
    """Gap over speed [...]; NaN where the car is slower than `min_speed_mps`."""
    speed = np.asarray(speed, dtype=np.float64)
    return np.where(speed > min_speed_mps, gap / np.maximum(speed, min_speed_mps), np.nan)


def spacing_error(gap: np.ndarray, speed: np.ndarray, standstill_m: float, headway_s: float) -> np.ndarray:
    """Gap minus the constant time-gap spacing policy's desired gap [...]."""
    return np.asarray(gap) - (standstill_m + headway_s * np.asarray(speed))


def control_error(gap: np.ndarray, speed: np.ndarray, standstill_m: float, headway_s: float) -> float:
    """The spacing-error RMS relative to the mean desired gap (the paper's "control error", a fraction), over the
    finite car-steps; NaN where there are none."""
    desired = standstill_m + headway_s * np.asarray(speed, dtype=float)
    err = np.asarray(gap, dtype=float) - desired
    ok = np.isfinite(err)
    return float(np.sqrt(np.mean(err[ok] ** 2)) / np.mean(desired[ok])) if ok.any() else float("nan")


def following(gap: np.ndarray, speed: np.ndarray, standstill_m: float, headway_s: float,
              factor: float = 3.0) -> np.ndarray:
    """True where a car is following the one ahead: gap below `factor` desired gaps (the reward's follow range)."""
    return np.asarray(gap) < factor * (standstill_m + headway_s * np.asarray(speed))


def platoon_leader(gap: np.ndarray) -> int:
    """On a closed path, the car with the largest mean gap ahead: the one that follows nobody."""
    return int(np.nanargmax(np.nanmean(np.asarray(gap, dtype=np.float64), axis=0)))


def rms(x: np.ndarray, axis: int | tuple[int, ...] | None = None) -> np.ndarray | float:
    """Root mean square ignoring NaN."""
    x = np.asarray(x, dtype=np.float64)
    with warnings.catch_warnings():  # an all-NaN slice is NaN, not a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.sqrt(np.nanmean(x * x, axis=axis))


def platoon_order(s0: np.ndarray, lap_m: float, leader: int = 0) -> np.ndarray:
    """Car indices from `leader` backwards along the path (each one follows the previous)."""
    behind = (np.asarray(s0)[leader] - np.asarray(s0)) % lap_m
    return np.argsort(behind, kind="stable")


def string_stability_gains(spacing_err: np.ndarray, order: Sequence[int]) -> np.ndarray:
    """||e_k||_2 / ||e_{k-1}||_2 for followers k = order[1:], over time axis 0 of `spacing_err [T, N]`."""
    e = np.nan_to_num(np.asarray(spacing_err, dtype=np.float64))
    norms = np.sqrt(np.sum(e * e, axis=0))[list(order)]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(norms[:-1] > 0, norms[1:] / norms[:-1], np.nan)


def lane_deviation(d: np.ndarray) -> tuple[float, float]:
    """(mean |d|, max |d|) in metres, NaN ignored."""
    a = np.abs(np.asarray(d, dtype=np.float64))
    return float(np.nanmean(a)), float(np.nanmax(a))


def conflict_occupancy(s: np.ndarray, conflict_points: Sequence[tuple[float, float]], lap_m: float,
                       zone_m: float) -> np.ndarray:
    """[T, P] True while one car is within `zone_m` of conflict point p's first pass and another of its second."""
    s = np.asarray(s, dtype=np.float64)
    out = np.zeros((s.shape[0], len(conflict_points)), dtype=bool)
    n = s.shape[-1]
    for p, (s_first, s_second) in enumerate(conflict_points):
        in_a = np.abs(wrap_to_half_lap(s - s_first, lap_m)) < zone_m  # [T, N]
        in_b = np.abs(wrap_to_half_lap(s - s_second, lap_m)) < zone_m
        both = in_a[:, :, None] & in_b[:, None, :] & ~np.eye(n, dtype=bool)[None]
        out[:, p] = both.any(axis=(1, 2))
    return out


def count_onsets(flags: np.ndarray) -> int:
    """Number of False -> True transitions along axis 0 (a flag already True at t=0 counts once)."""
    f = np.asarray(flags, dtype=bool)
    if f.shape[0] == 0:
        return 0
    prev = np.concatenate([np.zeros_like(f[:1]), f[:-1]], axis=0)
    return int(np.sum(f & ~prev))


def crossing_conflicts(s: np.ndarray, conflict_points: Sequence[tuple[float, float]], lap_m: float,
                       zone_m: float) -> int:
    """Conflict episodes: onsets of two cars in one crossing's zone at once, one on each pass."""
    return count_onsets(conflict_occupancy(s, conflict_points, lap_m, zone_m))


def belief_error(mean: np.ndarray, truth: np.ndarray, lap_m: float) -> np.ndarray:
    """Track-frame belief error [..., 5] = mean - truth, s wrapped to the lap, heading error wrapped."""
    err = np.asarray(mean, dtype=np.float64) - np.asarray(truth, dtype=np.float64)
    err[..., 0] = wrap_to_half_lap(err[..., 0], lap_m)
    err[..., 2] = wrap_angle(err[..., 2])
    return err


def nees(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Normalized estimation error squared e^T P^-1 e [...] (NaN where P is singular)."""
    err = np.asarray(err, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    out = np.full(err.shape[:-1], np.nan)
    ok = np.linalg.det(cov) > 0
    if np.any(ok):
        sol = np.linalg.solve(cov[ok], err[ok][..., None])[..., 0]
        out[ok] = np.sum(err[ok] * sol, axis=-1)
    return out


def summarize(x: np.ndarray) -> dict[str, float | None]:
    """mean, median, min, max of the finite values (None when there are none)."""
    x = np.asarray(x, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": None, "median": None, "min": None, "max": None}
    return {"mean": float(x.mean()), "median": float(np.median(x)), "min": float(x.min()), "max": float(x.max())}


def finite_or_none(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None
