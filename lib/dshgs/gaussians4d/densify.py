"""Densification and pruning of 4D Gaussians: the 3DGS rules on the sliced 2D gradients.

Like gsplat's default strategy, applied to Gaussians sliced at the training frame's time:
every `refine_every` steps in [refine_start, refine_stop), a Gaussian whose mean screen-space
gradient (pixels scaled to NDC as gsplat does) exceeds `grad2d` is cloned when its largest
spatial scale is at most `grow_scale3d` x scene extent, else split in two (samples of its
own 4D distribution, every scale / 1.6, as 4DGS splits in 4D). Gaussians with opacity
below `prune_opacity`, a spatial scale above `prune_scale3d` x extent, or a marginal p(t)
under the cull threshold at every frame of the clip are removed. `max_gaussians` caps the
count: when growth would pass it, only the Gaussians with the largest gradients grow.

The optimiser (torch Adam, one parameter per group, group "name" = parameter name) is
edited in place: moments are selected with the Gaussians, new Gaussians start with zero
moments.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..gaussians.surgery import swap_param
from . import slicing
from .model import PARAM_NAMES, Gaussians4D, means4d


@dataclass
class DensifyConfig:
    refine_start: int = 100
    refine_stop: int = 1500
    refine_every: int = 100
    grad2d: float = 2e-4
    grow_scale3d: float = 0.01
    prune_opacity: float = 0.005
    prune_scale3d: float = 0.1
    max_gaussians: int = 20000


class Densifier4D:
    """Accumulates screen-space gradients and edits the model + optimiser."""

    def __init__(self, cfg: DensifyConfig, scene_extent: float, seed: int = 0):
        self.cfg = cfg
        self.extent = float(scene_extent)
        self.grad_sum = torch.zeros(0)
        self.count = torch.zeros(0)
        # split samples come from this (CPU) generator: deterministic, and resumable
        self.gen = torch.Generator().manual_seed(seed)

    def reset(self, n: int, device: torch.device) -> None:
        self.grad_sum = torch.zeros(n, device=device)
        self.count = torch.zeros(n, device=device)

    def state_dict(self) -> dict:
        return {"grad_sum": self.grad_sum.cpu(), "count": self.count.cpu(),
                "gen": self.gen.get_state()}

    def load_state_dict(self, d: dict) -> None:
        dev = self.grad_sum.device
        self.grad_sum, self.count = d["grad_sum"].to(dev), d["count"].to(dev)
        self.gen.set_state(d["gen"])

    @torch.no_grad()
    def accumulate(self, grad2d: Tensor | None, radii: Tensor, index: Tensor, width: int,
                   height: int) -> None:
        """Add one render's screen-space gradients: grad2d [M,2] (d loss / d means2d, pixels)
        and radii [M,2] of the rendered Gaussians, index [M] (long) into the model."""
        if grad2d is None or index.numel() == 0:
            return
        g = grad2d.clone()
        g[:, 0] *= 0.5 * width
        g[:, 1] *= 0.5 * height
        vis = (radii > 0).all(-1)
        idx = index[vis]
        self.grad_sum.index_add_(0, idx, g[vis].norm(dim=-1))
        self.count.index_add_(0, idx, torch.ones_like(idx, dtype=self.count.dtype))

    def due(self, step: int) -> bool:
        c = self.cfg
        return c.refine_start <= step < c.refine_stop and step % c.refine_every == 0 and step > 0

    @torch.no_grad()
    def refine(self, model: Gaussians4D, opt: torch.optim.Optimizer, times: Tensor) -> dict:
        """Grow then prune; returns counts {"cloned", "split", "pruned"} and "capped" (the
        cap left out some of the Gaussians that wanted to grow)."""
        c = self.cfg
        n = len(model)
        avg = self.grad_sum / self.count.clamp_min(1)
        big_grad = (avg > c.grad2d) & (self.count > 0)
        scale3 = torch.exp(model.params["log_scales"][:, :3]).amax(-1)
        small = scale3 <= c.grow_scale3d * self.extent
        room = max(c.max_gaussians - n, 0)
        candidates = torch.nonzero(big_grad).flatten()
        capped = candidates.numel() > room
        if capped:  # keep the largest gradients within the cap
            order = torch.argsort(avg[candidates], descending=True)
            candidates = candidates[order[:room]]
        grow = torch.zeros(n, dtype=torch.bool, device=model.device)
        grow[candidates] = True
        clone_idx = torch.nonzero(grow & small).flatten()
        split_idx = torch.nonzero(grow & ~small).flatten()

        new = {}
        if clone_idx.numel() or split_idx.numel():
            new = _grown(model, clone_idx, split_idx, self.gen)
            # a split Gaussian is replaced by its two samples: shrink the original too
            if split_idx.numel():
                ls = model.params["log_scales"].detach().clone()
                ls[split_idx] -= math.log(1.6)
                first = new.pop("_first_sample")
                means = model.params["means"].detach().clone()
                tms = model.params["times"].detach().clone()
                means[split_idx], tms[split_idx] = first[:, :3], first[:, 3]
                _replace_values(model, opt, {"log_scales": ls, "means": means, "times": tms},
                                split_idx)
            else:
                new.pop("_first_sample", None)
            _append(model, opt, new)

        keep = self.keep_mask(model, times)
        pruned = int((~keep).sum())
        if pruned:
            _select(model, opt, torch.nonzero(keep).flatten())
        self.reset(len(model), model.device)
        return {"cloned": int(clone_idx.numel()), "split": int(split_idx.numel()),
                "pruned": pruned, "capped": bool(capped)}

    @torch.no_grad()
    def keep_mask(self, model: Gaussians4D, times: Tensor) -> Tensor:
        """Gaussians to keep: opaque enough, not huge, and seen at some frame."""
        c = self.cfg
        keep = model.opacities >= c.prune_opacity
        scale3 = torch.exp(model.params["log_scales"][:, :3]).amax(-1)
        keep &= scale3 <= c.prune_scale3d * self.extent
        keep &= visible_somewhen(model, times)
        return keep


@torch.no_grad()
def visible_somewhen(model: Gaussians4D, times: Tensor,
                     cull: float = slicing.CULL_THRESHOLD) -> Tensor:
    """bool [N]: p(t) >= cull at one of `times` [F] at least (else it is never rendered).

    p(t) falls off with |t - mu_t| on both sides, so its largest value over the frames is at
    the frame time nearest mu_t: one marginal per Gaussian (a sorted search), not the [N,F]
    table, which on a long clip is GBs of temporaries per refinement (168k x 600 frames)."""
    if len(model) == 0:
        return torch.zeros(0, dtype=torch.bool, device=model.device)
    ts = times.to(model.device).flatten().sort().values
    p = model.params
    mu = p["times"].detach()
    hi = torch.searchsorted(ts, mu).clamp(0, len(ts) - 1)
    lo = (hi - 1).clamp_min(0)
    near = torch.where((ts[hi] - mu).abs() < (ts[lo] - mu).abs(), ts[hi], ts[lo])
    var = slicing.time_variance(p["log_scales"], p["q_left"], p["q_right"]).detach()
    return slicing.marginal(near, mu, var) >= cull


def _grown(model: Gaussians4D, clone_idx: Tensor, split_idx: Tensor,
           gen: torch.Generator) -> dict[str, Tensor]:
    """Parameters of the new Gaussians: copies of clone_idx, and for split_idx the second
    of two samples of each (the first replaces the original, under key _first_sample)."""
    p = {k: model.params[k].detach() for k in PARAM_NAMES}
    parts = [{k: p[k][clone_idx] for k in PARAM_NAMES}]
    first = means4d(p)[split_idx]
    if split_idx.numel():
        L = slicing.scale_rotation_4d(p["log_scales"][split_idx], p["q_left"][split_idx],
                                      p["q_right"][split_idx])
        z = torch.randn(2, split_idx.numel(), 4, generator=gen).to(L.device)
        samples = means4d(p)[split_idx][None] + (L[None] * z[..., None, :]).sum(-1)
        first = samples[0]
        second = {k: p[k][split_idx] for k in PARAM_NAMES}
        second["means"], second["times"] = samples[1, :, :3], samples[1, :, 3]
        second["log_scales"] = second["log_scales"] - math.log(1.6)
        parts.append(second)
    out = {k: torch.cat([d[k] for d in parts]) for k in PARAM_NAMES}
    out["_first_sample"] = first
    return out


def _group(opt: torch.optim.Optimizer, name: str) -> dict:
    for g in opt.param_groups:
        if g.get("name") == name:
            return g
    raise KeyError(name)


def _swap(model: Gaussians4D, opt: torch.optim.Optimizer, name: str, value: Tensor,
          state_fn) -> None:
    """Replace parameter `name` by `value` (a new leaf) and its Adam moments by state_fn(m)."""
    new = value.detach().clone().requires_grad_(True)
    swap_param(opt, _group(opt, name), new, lambda _, m: state_fn(m))
    model.params[name] = new


def _append(model: Gaussians4D, opt: torch.optim.Optimizer, new: dict[str, Tensor]) -> None:
    for k in PARAM_NAMES:
        extra = new[k]
        _swap(model, opt, k, torch.cat([model.params[k].detach(), extra]),
              lambda m, extra=extra: torch.cat([m, torch.zeros_like(extra)]))


def _select(model: Gaussians4D, opt: torch.optim.Optimizer, index: Tensor) -> None:
    for k in PARAM_NAMES:
        _swap(model, opt, k, model.params[k].detach()[index], lambda m: m[index])


def _replace_values(model: Gaussians4D, opt: torch.optim.Optimizer,
                    values: dict[str, Tensor], changed: Tensor) -> None:
    """Overwrite some parameters' values (same shapes); moments of `changed` rows reset."""
    def reset_rows(m):
        m = m.clone()
        m[changed] = 0
        return m
    for k, v in values.items():
        _swap(model, opt, k, v, reset_rows)


def select_gaussians(model: Gaussians4D, opt: torch.optim.Optimizer | None, index: Tensor) -> None:
    """Keep only `index` (long) of the model (and of the optimiser's moments, if given)."""
    if opt is None:
        for k in PARAM_NAMES:
            model.params[k] = model.params[k].detach()[index].clone().requires_grad_(
                model.params[k].requires_grad)
        return
    _select(model, opt, index)
