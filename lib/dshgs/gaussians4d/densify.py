"""Densification and pruning of 4D Gaussians: the one engine (gaussians/strategy.py) on the
sliced 2D gradients.

The 3DGS rules, applied to Gaussians sliced at the training frame's time: each render adds
the gradients of the Gaussians it drew (meta["index"]: the rows of the slice). What is 4D
here is small: the parameter names; a split samples two children from the Gaussian's own
4D distribution and divides every scale, the temporal one too, by split_factor (as 4DGS
splits in 4D); and pruning, which has no opacity reset to wait for (stage 06 resets none),
removes the too large from the start, and also the Gaussians whose marginal p(t) is under
the cull threshold at every frame of the clip (never rendered).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from ..errors import DshgsError
from ..gaussians.ops import normal
from ..gaussians.strategy import DefaultStrategy
from ..raster.projection import quat_to_rotmat
from . import slicing
from .model import means4d


@dataclass
class Strategy4D(DefaultStrategy):
    times: Tensor | None = None   # [F] the clip's frame times (never-visible pruning)

    LOG_SCALES: ClassVar[str] = "log_scales"
    OPACITIES: ClassVar[str] = "opacity_logits"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.times is None:
            raise DshgsError("Strategy4D: `times` (the clip's frame times) is needed to prune the never visible")

    def split_children(self, params, sel: Tensor) -> dict[str, Tensor]:
        p = {k: params[k].detach() for k in ("means", "times", "log_scales", "q_left", "q_right")}
        L = slicing.scale_rotation_4d(p["log_scales"][sel], p["q_left"][sel], p["q_right"][sel])
        z = normal((2, len(sel), 4), self.generator, L)
        samples = means4d(p)[sel][None] + (L[None] * z[..., None, :]).sum(-1)  # [2,S,4]
        return {"means": samples[..., :3].reshape(-1, 3), "times": samples[..., 3].reshape(-1),
                "log_scales": (p["log_scales"][sel] - math.log(self.split_factor)).repeat(2, 1)}

    def prune_mask(self, params, state, step: int) -> Tensor:
        big3d = self.spatial_scale(params) > self.prune_scale3d * state["scene_scale"]
        return (self.opacity(params) < self.prune_opa) | big3d | ~visible_somewhen(params, self.times)


@torch.no_grad()
def visible_somewhen(params: dict[str, Tensor], times: Tensor,
                     cull: float = slicing.CULL_THRESHOLD) -> Tensor:
    """bool [N]: p(t) >= cull at one of `times` [F] at least (else it is never rendered), for
    the 4D Gaussians `params` (Gaussians4D.params).

    p(t) falls off with |t - mu_t| on both sides, so its largest value over the frames is at
    the frame time nearest mu_t: one marginal per Gaussian (a sorted search), not the [N,F]
    table, which on a long clip is GBs of temporaries per refinement (168k x 600 frames)."""
    mu = params["times"].detach()
    if len(mu) == 0:
        return torch.zeros(0, dtype=torch.bool, device=mu.device)
    ts = times.to(mu.device).flatten().sort().values
    hi = torch.searchsorted(ts, mu).clamp(0, len(ts) - 1)
    lo = (hi - 1).clamp_min(0)
    near = torch.where((ts[hi] - mu).abs() < (ts[lo] - mu).abs(), ts[hi], ts[lo])
    var = slicing.time_variance(params["log_scales"], params["q_left"], params["q_right"]).detach()
    return slicing.marginal(near, mu, var) >= cull


@dataclass
class RigidStrategy(DefaultStrategy):
    """The 3DGS rules for the rigid movers' Gaussians (rigid.py), in their objects' frames:
    the params are RigidLayer.rows() (the object index is carried along as a row); the
    statistics come from the rigid rows of the joint render (render_dynamic's means2d after
    the 4D slice's M rows, radii and rigid_index). No opacity reset."""

    LOG_SCALES: ClassVar[str] = "log_scales"
    OPACITIES: ClassVar[str] = "opacity_logits"

    def split_children(self, params, sel: Tensor) -> dict[str, Tensor]:
        scales = torch.exp(params["log_scales"].detach()[sel])
        R = quat_to_rotmat(params["quats"].detach()[sel])
        noise = normal((2, len(sel), 3), self.generator, scales)
        samples = torch.einsum("nij,nj,bnj->bni", R, scales, noise)  # [2,S,3]
        return {"means": (params["means"].detach()[sel] + samples).reshape(-1, 3),
                "log_scales": torch.log(scales / self.split_factor).repeat(2, 1)}


class RowGradient:
    """means2d's gradient rows [lo, hi) as the `means2d` a strategy reads (.grad only): the
    rigid rows of a render that drew the 4D slice first."""

    def __init__(self, means2d: Tensor, lo: int, hi: int):
        self.grad = None if means2d.grad is None else means2d.grad[:, lo:hi]
