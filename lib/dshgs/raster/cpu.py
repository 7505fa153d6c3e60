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
from .projection import Projected


class _CompositeCpp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, radii, depths, width, height):
        ext = cpu_ext.load()
        means2d, conics, colors, opacities = (
            t.contiguous() for t in (means2d, conics, colors, opacities))
        radii = radii.to(torch.int32).contiguous()
        depths = depths.detach().to(means2d.dtype).contiguous()
        render, T_final, last, offsets, flat_ids, alpha = ext.forward(
            means2d, conics, colors, opacities, radii, depths, width, height)
        ctx.save_for_backward(means2d, conics, colors, opacities, radii, offsets, flat_ids,
                              T_final, last)
        ctx.size = (width, height)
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


class _ProjectCpp(torch.autograd.Function):
    """means [N,3], covars [N,3,3] -> means2d [C,N,2], conics [C,N,3], depths [C,N], radii,
    visible [C,N]."""

    @staticmethod
    def forward(ctx, means, covars, opacities, viewmats, Ks, width, height, near, far, eps2d):
        ext = cpu_ext.load()
        means, covars = means.contiguous(), covars.contiguous()
        viewmats = viewmats.detach().to(means.dtype).contiguous()
        Ks = Ks.detach().to(means.dtype).contiguous()
        means2d, conics, depths, radii, visible = ext.project_forward(
            means, covars, opacities.detach().to(means.dtype).contiguous(), viewmats, Ks,
            width, height, near, far, eps2d)
        ctx.save_for_backward(means, covars, viewmats, Ks)
        ctx.args = (width, height, near, far, eps2d)
        ctx.mark_non_differentiable(radii, visible)
        return means2d, conics, depths, radii, visible

    @staticmethod
    def backward(ctx, g_means2d, g_conics, g_depths, _g_radii, _g_visible):
        means, covars, viewmats, Ks = ctx.saved_tensors
        gm, gc = _project_backward(means, covars, viewmats, Ks, ctx.args, g_means2d, g_conics,
                                   g_depths)
        return gm, gc, None, None, None, None, None, None, None, None


class _QuatProjectCpp(torch.autograd.Function):
    """_CovarCpp then _ProjectCpp as one autograd node: means [N,3], quats [N,4],
    scales [N,3] -> what _ProjectCpp returns. One node instead of two saves the per-node
    overhead, which is a few percent of a small scene's step."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmats, Ks, width, height, near, far,
                eps2d):
        ext = cpu_ext.load()
        means, quats, scales = means.contiguous(), quats.contiguous(), scales.contiguous()
        covars = ext.covar_forward(quats, scales)
        viewmats = viewmats.detach().to(means.dtype).contiguous()
        Ks = Ks.detach().to(means.dtype).contiguous()
        means2d, conics, depths, radii, visible = ext.project_forward(
            means, covars, opacities.detach().to(means.dtype).contiguous(), viewmats, Ks,
            width, height, near, far, eps2d)
        ctx.save_for_backward(means, quats, scales, covars, viewmats, Ks)
        ctx.args = (width, height, near, far, eps2d)
        ctx.mark_non_differentiable(radii, visible)
        return means2d, conics, depths, radii, visible

    @staticmethod
    def backward(ctx, g_means2d, g_conics, g_depths, _g_radii, _g_visible):
        means, quats, scales, covars, viewmats, Ks = ctx.saved_tensors
        gm, gcov = _project_backward(means, covars, viewmats, Ks, ctx.args, g_means2d,
                                     g_conics, g_depths)
        gq = gs = None
        if ctx.needs_input_grad[1] or ctx.needs_input_grad[2]:
            gq, gs = cpu_ext.load().covar_backward(quats, scales, gcov)
        return gm, gq, gs, None, None, None, None, None, None, None, None


def _project_backward(means, covars, viewmats, Ks, args, g_means2d, g_conics, g_depths):
    C, N = viewmats.shape[0], means.shape[0]
    z = lambda *s: torch.zeros(*s, dtype=means.dtype)  # noqa: E731
    g_means2d = z(C, N, 2) if g_means2d is None else g_means2d
    g_conics = z(C, N, 3) if g_conics is None else g_conics
    g_depths = z(C, N) if g_depths is None else g_depths
    return cpu_ext.load().project_backward(means, covars, viewmats, Ks, *args, g_means2d,
                                           g_conics, g_depths)


class _CovarCpp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, quats, scales):
        quats, scales = quats.contiguous(), scales.contiguous()
        ctx.save_for_backward(quats, scales)
        return cpu_ext.load().covar_forward(quats, scales)

    @staticmethod
    def backward(ctx, g):
        quats, scales = ctx.saved_tensors
        gq, gs = cpu_ext.load().covar_backward(quats, scales, g.contiguous())
        return gq, gs


def covariance(quats: Tensor, scales: Tensor, impl: str) -> Tensor:
    """[N,3,3] covariances from quats [N,4] (wxyz) and scales [N,3]."""
    if impl == "cpp":
        return _CovarCpp.apply(quats, scales.to(quats.dtype))
    from .projection import covariance_from_quat_scale
    return covariance_from_quat_scale(quats, scales)


def project(means, covars, opacities, viewmats, Ks, width, height, near, far, eps2d, impl,
            quats=None, scales=None):
    """Projection for the cpu backend; the compiled one unless cameras need gradients.

    Give `covars`, or `quats` and `scales` (then the compiled path computes the covariances
    inside the same autograd node)."""
    if impl == "cpp" and not (viewmats.requires_grad or Ks.requires_grad):
        op = opacities if opacities.dim() == 2 else opacities[None].expand(viewmats.shape[0], -1)
        args = (op, viewmats, Ks, int(width), int(height), float(near), float(far), float(eps2d))
        if covars is None:
            out = _QuatProjectCpp.apply(means, quats.to(means.dtype), scales.to(means.dtype), *args)
        else:
            out = _ProjectCpp.apply(means, covars.to(means.dtype), *args)
        means2d, conics, depths, radii, visible = out
        return Projected(means2d=means2d, conics=conics, depths=depths, radii=radii,
                         valid=visible, means_cam=None)
    if covars is None:
        covars = covariance(quats, scales, impl)
    from .projection import project as project_torch
    return project_torch(means, covars, opacities, viewmats, Ks, width, height, near, far,
                         eps2d)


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
