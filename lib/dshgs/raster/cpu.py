"""The `cpu` backend's compositing step: compiled kernel if it builds, else PyTorch.

`composite(...)` takes projected Gaussians and returns colours and alphas; it picks the
implementation from env DSHGS_RASTER ("auto" (default) | "cpp" | "torch"):
auto uses the compiled kernel when the tensors are on the CPU and it builds, else the
PyTorch compositor; "cpp" raises if the kernel cannot be built; "torch" never compiles.
"""
from __future__ import annotations

import os

import torch
from torch import Tensor

from ..errors import DshgsError
from . import composite_torch, cpu_ext


class _CompositeCpp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, radii, depths, width, height):
        ext = cpu_ext.load()
        means2d, conics, colors, opacities = (
            t.contiguous() for t in (means2d, conics, colors, opacities))
        radii = radii.to(torch.int32).contiguous()
        depths = depths.detach().to(means2d.dtype).contiguous()
        render, T_final, last, offsets, flat_ids = ext.forward(
            means2d, conics, colors, opacities, radii, depths, width, height)
        ctx.save_for_backward(means2d, conics, colors, opacities, radii, offsets, flat_ids,
                              T_final, last)
        ctx.size = (width, height)
        ctx.mark_non_differentiable(last)
        alpha = (1.0 - T_final)[..., None]
        return render, alpha

    @staticmethod
    def backward(ctx, g_render, g_alpha):
        means2d, conics, colors, opacities, radii, offsets, flat_ids, T_final, last = \
            ctx.saved_tensors
        width, height = ctx.size
        if g_render is None:
            g_render = torch.zeros(means2d.shape[0], height, width, colors.shape[-1],
                                   dtype=means2d.dtype)
        if g_alpha is None:
            g_alpha = torch.zeros(means2d.shape[0], height, width, 1, dtype=means2d.dtype)
        ext = cpu_ext.load()
        gm, gc, gcol, go = ext.backward(
            means2d, conics, colors, opacities, radii, offsets, flat_ids, T_final, last,
            g_render.to(means2d.dtype).contiguous(),
            g_alpha[..., 0].to(means2d.dtype).contiguous(), width, height)
        return gm, gc, gcol, go, None, None, None, None


def implementation(device: torch.device) -> str:
    """'cpp' or 'torch': what `composite` will use for tensors on `device`."""
    choice = os.environ.get("DSHGS_RASTER", "auto").lower()
    if choice not in ("auto", "cpp", "torch"):
        raise DshgsError(f"env DSHGS_RASTER={choice!r} is not auto|cpp|torch; unset it or "
                         f"pick one of those")
    if choice == "torch" or device.type != "cpu":
        return "torch"
    if cpu_ext.load() is not None:
        return "cpp"
    if choice == "cpp":
        raise DshgsError(f"DSHGS_RASTER=cpp but the CPU kernel did not build "
                         f"({cpu_ext.failure_reason()}); check g++ and ninja, or unset it")
    return "torch"


def composite(means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor,
              radii: Tensor, depths: Tensor, width: int, height: int,
              impl: str | None = None) -> tuple[Tensor, Tensor]:
    """Front-to-back compositing of projected Gaussians.

    means2d [C,N,2], conics [C,N,3], colors [C,N,D], opacities [C,N] in [0,1], radii
    [C,N,2] int (0 = culled), depths [C,N] (sort key). Returns colours [C,H,W,D] without
    background and alphas [C,H,W,1]. All float inputs must share one dtype.
    """
    impl = impl or implementation(means2d.device)
    if impl == "cpp":
        return _CompositeCpp.apply(means2d, conics, colors, opacities, radii, depths,
                                   int(width), int(height))
    return composite_torch.composite(means2d, conics, colors, opacities, radii, depths,
                                     int(width), int(height))
