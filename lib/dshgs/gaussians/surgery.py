"""Optimiser surgery for densification, shared by the 3D and the 4D Gaussians: when a
parameter tensor is replaced (rows cloned, split, pruned or reset), its Adam moments follow
row for row, so a grown Gaussian starts with fresh moments and a kept one keeps its own."""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor


def swap_param(opt: torch.optim.Optimizer, group: dict, new: Tensor,
               moment_fn: Callable[[str, Tensor], Tensor]) -> None:
    """Make `new` the (only) parameter of `group` in `opt`, carrying the old parameter's
    state: each per-row moment (a tensor with dim > 0, e.g. exp_avg, exp_avg_sq) becomes
    moment_fn(key, moment); scalars such as Adam's `step` are kept as they are."""
    old = group["params"][0]
    st = opt.state.pop(old, None)
    if st is not None:
        opt.state[new] = {k: (moment_fn(k, v) if torch.is_tensor(v) and v.dim() > 0 else v)
                          for k, v in st.items()}
    group["params"] = [new]


def groups_holding(optimizers, name: str) -> list[tuple[torch.optim.Optimizer, dict]]:
    """The (optimiser, group) pairs that hold parameter `name`. The trainers keep their
    optimisers in two layouts: a dict of one optimiser per parameter (the 3D Gaussians,
    stage 05) or one optimiser with a group per parameter, the group's "name" saying which
    (the 4D Gaussians, stage 06). None: no optimiser (an edit of the parameters alone)."""
    if optimizers is None:
        return []
    if isinstance(optimizers, torch.optim.Optimizer):
        return [(optimizers, g) for g in optimizers.param_groups if g.get("name") == name]
    opt = optimizers.get(name)
    return [] if opt is None else [(opt, g) for g in opt.param_groups]
