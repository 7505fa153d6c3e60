"""Row edits of a set of Gaussians, for the 3D and the 4D Gaussians alike (gsplat's
strategy/ops.py): clone, split, remove, reset opacity.

`params` maps each name to a [N,...] tensor (the 3D model's ParameterDict, the 4D model's
dict of leaf tensors); `optimizers` is what gaussians/surgery.py's `groups_holding` reads
(or None); `state` holds running per-Gaussian statistics (any [N,...] tensor in it follows
the rows; None: there are none). Parameters, Adam moments and statistics are edited in
step, so row i means the same Gaussian in all three after every edit.
"""
from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor

from .surgery import groups_holding, swap_param


def _leaf_like(old: Tensor, data: Tensor) -> Tensor:
    """`data` as a parameter of the kind `old` is (an nn.Parameter in a ParameterDict stays
    one; a plain leaf tensor stays one), requiring grad as old did."""
    if isinstance(old, torch.nn.Parameter):
        return torch.nn.Parameter(data, requires_grad=old.requires_grad)
    return data.requires_grad_(old.requires_grad)


def _update(params, optimizers, param_fn: Callable[[str, Tensor], Tensor],
            moment_fn: Callable[[str, Tensor], Tensor]) -> None:
    for name in list(params.keys()):
        old = params[name]
        new = _leaf_like(old, param_fn(name, old.data))
        for opt, group in groups_holding(optimizers, name):
            swap_param(opt, group, new, moment_fn)
        params[name] = new


def _update_state(state: dict | None, fn: Callable[[Tensor], Tensor]) -> None:
    for k, v in (state or {}).items():
        if isinstance(v, Tensor):
            state[k] = fn(v)


def _zeros(n: int, like: Tensor) -> Tensor:
    return torch.zeros((n, *like.shape[1:]), dtype=like.dtype, device=like.device)


def duplicate(params, optimizers, state, mask: Tensor) -> None:
    """Clone the selected Gaussians, appended after the others (same parameters; fresh
    Adam moments)."""
    sel = torch.where(mask)[0]
    _update(params, optimizers, lambda _, p: torch.cat([p, p[sel]]),
            lambda _, v: torch.cat([v, _zeros(len(sel), v)]))
    _update_state(state, lambda v: torch.cat([v, v[sel]]))


def split(params, optimizers, state, mask: Tensor, children: dict[str, Tensor]) -> None:
    """Replace each selected Gaussian by two children, appended after the others: the rows
    of `children` ([2S,...]: the first child of every selected Gaussian, then the second)
    where given, a copy of the parent's row for every other parameter. Both children start
    with fresh Adam moments (3DGS: a split is two new Gaussians)."""
    sel = torch.where(mask)[0]
    rest = torch.where(~mask)[0]

    def param_fn(name: str, p: Tensor) -> Tensor:
        new = children[name] if name in children else p[sel].repeat((2,) + (1,) * (p.dim() - 1))
        return torch.cat([p[rest], new])

    _update(params, optimizers, param_fn, lambda _, v: torch.cat([v[rest], _zeros(2 * len(sel), v)]))
    _update_state(state, lambda v: torch.cat([v[rest], v[sel].repeat((2,) + (1,) * (v.dim() - 1))]))


def remove(params, optimizers, state, mask: Tensor) -> None:
    """Drop the selected Gaussians."""
    keep = torch.where(~mask)[0]
    _update(params, optimizers, lambda _, p: p[keep], lambda _, v: v[keep])
    _update_state(state, lambda v: v[keep])


def reset_opacity(params, optimizers, value: float, key: str = "opacities") -> None:
    """Clamp the opacities (logits under `key`) to at most `value` (3DGS opacity reset);
    zero their Adam moments."""
    logit = math.log(value / (1 - value))
    _update(params, optimizers, lambda name, p: torch.clamp_max(p, logit) if name == key else p,
            lambda _, v: v)
    for opt, _ in groups_holding(optimizers, key):
        for k, v in opt.state.get(params[key], {}).items():
            if k != "step" and isinstance(v, Tensor) and v.dim() > 0:
                v.zero_()


def normal(shape: tuple[int, ...], generator: torch.Generator | None, like: Tensor) -> Tensor:
    """Standard normal samples on like's device and dtype, from `generator` (drawn on its
    own device, then moved: a CPU generator draws the same numbers whatever the model
    trains on, and its state is a checkpoint's) or, without one, torch's global RNG."""
    if generator is None:
        return torch.randn(shape, dtype=like.dtype, device=like.device)
    return torch.randn(shape, generator=generator, dtype=like.dtype,
                       device=generator.device).to(like.device)
