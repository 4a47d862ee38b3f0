"""A minimal array-module shim so the maths in `shared/` is written once.

numpy is built in. The trainer registers torch (in `marlcc.trainer.torch_ops`) so the same
functions run batched on tensors; `shared/` itself never imports torch.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np


def _np_where_safe_div(num: Any, den: Any, eps: float) -> Any:
    return num / np.where(np.abs(den) < eps, np.where(den < 0, -eps, eps), den)


def _np_take(x: Any, idx: Any) -> Any:
    if x.ndim == 2 and idx.ndim == 2:  # the car's [1, M] case, without take_along_axis's index building
        return x[np.arange(x.shape[0])[:, None], idx]
    return np.take_along_axis(x, idx, axis=-1)


def _np_min_index(x: Any) -> tuple[Any, Any]:
    idx = np.argmin(x, axis=-1)
    return np.take_along_axis(x, idx[..., None], axis=-1)[..., 0], idx


def _np_smallest_k(x: Any, k: int) -> tuple[Any, Any]:
    idx = np.argsort(x, axis=-1, kind="stable")[..., :k]
    return np.take_along_axis(x, idx, axis=-1), idx


def _np_cholesky_ok(m: Any) -> Any:
    """Whether each matrix of m [..., n, n] has a Cholesky factor (is positive definite)."""
    try:
        np.linalg.cholesky(m)
        return np.ones(m.shape[:-2], dtype=bool)
    except np.linalg.LinAlgError:
        flat = m.reshape(-1, *m.shape[-2:])
        ok = np.empty(len(flat), dtype=bool)
        for i, one in enumerate(flat):
            try:
                np.linalg.cholesky(one)
                ok[i] = True
            except np.linalg.LinAlgError:
                ok[i] = False
        return ok.reshape(m.shape[:-2])


NUMPY = SimpleNamespace(
    name="numpy",
    sin=np.sin,
    cos=np.cos,
    tan=np.tan,
    arctan=np.arctan,
    arctan2=np.arctan2,
    sqrt=np.sqrt,
    abs=np.abs,
    sign=np.sign,
    floor=np.floor,
    exp=np.exp,
    stack=lambda arrays, axis=-1: np.stack(arrays, axis=axis),
    clip=np.clip,
    where=np.where,
    maximum=np.maximum,
    minimum=np.minimum,
    zeros_like=np.zeros_like,
    ones_like=np.ones_like,
    searchsorted=lambda edges, values: np.searchsorted(edges, values, side="right"),
    asarray=np.asarray,
    safe_div=_np_where_safe_div,
    amin=lambda x, axis=-1: np.min(x, axis=axis),
    amax=lambda x, axis=-1: np.max(x, axis=axis),
    full_like=np.full_like,
    remainder=np.remainder,
    to_float=lambda x: np.asarray(x, dtype=np.float64),
    take=_np_take,
    min_index=_np_min_index,
    smallest_k=_np_smallest_k,
    isfinite=np.isfinite,
    concat=lambda arrays, axis=-1: np.concatenate(arrays, axis=axis),
    einsum=np.einsum,
    cholesky=np.linalg.cholesky,
    cholesky_ok=_np_cholesky_ok,
    eigh=np.linalg.eigh,
    inv=np.linalg.inv,
    swap=lambda m: np.swapaxes(m, -1, -2),
    like=lambda x, values: np.asarray(values, dtype=x.dtype),
    eye_like=lambda x, n: np.eye(n, dtype=x.dtype),
    count=lambda mask: np.sum(mask, axis=-1),
)
"""Beyond numpy's names: `take(x, idx)` gathers along the last axis (idx of x's rank), `min_index(x)` is
(min, argmin) over the last axis, `smallest_k(x, k)` the k smallest (ascending) and their indices,
`to_float(mask)` a 0/1 float array; linear algebra on the last two axes (`cholesky` lower, `cholesky_ok` a bool
per matrix, `eigh`, `inv`, `swap` the transpose), `like(x, values)` an array of x's dtype (and device),
`eye_like(x, n)`, `count(mask)` the True entries along the last axis (an integer array)."""

_REGISTRY: list[tuple[type, SimpleNamespace]] = []


def register(array_type: type, ops: SimpleNamespace) -> None:
    """Make `ops_for` return `ops` for arrays of `array_type` (the trainer registers torch.Tensor)."""
    if all(t is not array_type for t, _ in _REGISTRY):
        _REGISTRY.append((array_type, ops))


def ops_for(x: Any) -> SimpleNamespace:
    """The array module for `x`: a registered one for its type, numpy otherwise."""
    for array_type, ops in _REGISTRY:
        if isinstance(x, array_type):
            return ops
    return NUMPY


def wrap_angle(angle: Any) -> Any:
    """Wrap radians to [-pi, pi)."""
    xp = ops_for(angle)
    return angle - 2.0 * np.pi * xp.floor((angle + np.pi) / (2.0 * np.pi))
