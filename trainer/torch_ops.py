"""torch implementation of the `shared.xp` array-module shim, registered on import."""

from __future__ import annotations

from types import SimpleNamespace

import torch

from marlcc.shared import xp


def _maximum(a, b):
    return torch.clamp(a, min=b) if not torch.is_tensor(b) else torch.maximum(a, b)


def _minimum(a, b):
    return torch.clamp(a, max=b) if not torch.is_tensor(b) else torch.minimum(a, b)


def _where(cond, a, b):
    return torch.where(cond, a, b)


def _safe_div(num, den, eps: float):
    return num / torch.where(den.abs() < eps, torch.where(den < 0, -eps, eps).to(den.dtype), den)


def _searchsorted(edges, values):
    return torch.searchsorted(edges, values.contiguous(), right=True)


TORCH = SimpleNamespace(
    name="torch",
    sin=torch.sin,
    cos=torch.cos,
    tan=torch.tan,
    arctan=torch.atan,
    arctan2=torch.atan2,
    sqrt=torch.sqrt,
    abs=torch.abs,
    sign=torch.sign,
    floor=torch.floor,
    exp=torch.exp,
    stack=lambda arrays, axis=-1: torch.stack(list(arrays), dim=axis),
    clip=torch.clamp,
    where=_where,
    maximum=_maximum,
    minimum=_minimum,
    zeros_like=torch.zeros_like,
    ones_like=torch.ones_like,
    searchsorted=_searchsorted,
    asarray=torch.as_tensor,
    safe_div=_safe_div,
    amin=lambda x, axis=-1: torch.amin(x, dim=axis),
    amax=lambda x, axis=-1: torch.amax(x, dim=axis),
    full_like=torch.full_like,
    remainder=torch.remainder,
    to_float=lambda x: x.float() if x.dtype == torch.bool else x,
    take=lambda x, idx: x.gather(-1, idx),
    min_index=lambda x: tuple(x.min(dim=-1)),
    smallest_k=lambda x, k: tuple(torch.topk(x, k, dim=-1, largest=False)),
    isfinite=torch.isfinite,
    concat=lambda arrays, axis=-1: torch.cat(list(arrays), dim=axis),
    einsum=torch.einsum,
    cholesky=lambda m: torch.linalg.cholesky_ex(m)[0],
    cholesky_ok=lambda m: torch.linalg.cholesky_ex(m)[1] == 0,
    eigh=torch.linalg.eigh,
    inv=torch.linalg.inv,
    swap=lambda m: m.transpose(-1, -2),
    like=lambda x, values: torch.as_tensor(values, dtype=x.dtype, device=x.device),
    eye_like=lambda x, n: torch.eye(n, dtype=x.dtype, device=x.device),
    count=lambda mask: mask.sum(-1),
)

xp.register(torch.Tensor, TORCH)
