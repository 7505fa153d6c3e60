"""The compiled slice of 4D Gaussians (raster/kernel/slice4d.h) as autograd Functions.

slicing.slice_at written out as dozens of small elementwise ops over [M,4,4,4] temporaries
was ~85% of a 06 training step on the CPU; the fused op does the whole slice, its
hand-derived backward and (through `index`) the gather of the visible rows in one loop
over Gaussians each. Same maths as slicing.slice_at_torch, which stays the reference
(tests/gaussians4d/test_slice_cpp.py) and the fallback: CUDA tensors, a kernel that does
not build, DSHGS_RASTER=torch, or `ENABLED = False` (what the tests set to force it).
"""
from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from ..raster import cpu as raster_cpu
from ..raster import cpu_ext

# Off: every caller takes the PyTorch reference (tests compare the two through this).
ENABLED = True


def usable(xyz: Tensor, times: Tensor, log_scales: Tensor, q_left: Tensor, q_right: Tensor,
           t=0.0) -> bool:
    """Whether the fused op can stand in for the PyTorch slice on these tensors (those of
    `slice_rows`): unbatched ([N,3], [N], [N,4] x3), on the CPU, one float dtype, t not a
    tensor that wants a gradient, and the kernel built."""
    if not ENABLED or (isinstance(t, Tensor) and (t.requires_grad or t.numel() != 1)):
        return False
    dt = xyz.dtype
    if dt not in (torch.float32, torch.float64):
        return False
    shaped = xyz.dim() == 2 and xyz.shape[-1] == 3 and times.dim() == 1 and all(
        x.dim() == 2 and x.shape[-1] == 4 for x in (log_scales, q_left, q_right))
    if not shaped or any(x.device.type != "cpu" or x.dtype != dt
                         for x in (xyz, times, log_scales, q_left, q_right)):
        return False
    return raster_cpu.implementation(xyz.device) == "cpp"


class _Slice4D(torch.autograd.Function):
    """(xyz [N,3], times [N], log_scales, q_left, q_right [N,4]) -> mean [M,3], cov
    [M,3,3], p [M] at time t, rows `index` (int64 [M], distinct) or all N."""

    @staticmethod
    def forward(ctx, xyz, times, log_scales, q_left, q_right, index, t, min_std):
        ext = cpu_ext.load()
        ins = _prepare(xyz, times, log_scales, q_left, q_right)
        mean, cov, p = ext.slice4d_forward(*ins, index, t, min_std)
        ctx.save_for_backward(*ins, index)
        ctx.args = (t, min_std)
        return mean, cov, p

    @staticmethod
    @once_differentiable  # the kernel's backward has no backward: say so, not a silent 0
    def backward(ctx, g_mean, g_cov, g_p):
        xyz, times, ls, ql, qr, index = ctx.saved_tensors
        M = xyz.shape[0] if index is None else index.shape[0]
        z = lambda *s: torch.zeros(*s, dtype=xyz.dtype)  # noqa: E731
        g_mean = z(M, 3) if g_mean is None else g_mean
        g_cov = z(M, 3, 3) if g_cov is None else g_cov
        g_p = z(M) if g_p is None else g_p
        grads = cpu_ext.load().slice4d_backward(xyz, times, ls, ql, qr, index, *ctx.args,
                                                g_mean, g_cov, g_p)
        return (*grads, None, None, None)


def _prepare(xyz, times, log_scales, q_left, q_right):
    # the kernel reads xyz rows and times with their strides (means4d[:, :3] and
    # means4d[:, 3] need no copy); the [N,4] parameters it reads contiguous
    if xyz.stride(-1) != 1:
        xyz = xyz.contiguous()
    return xyz, times, log_scales.contiguous(), q_left.contiguous(), q_right.contiguous()


def slice_rows(xyz: Tensor, times: Tensor, log_scales: Tensor, q_left: Tensor,
               q_right: Tensor, index: Tensor | None, t: float,
               min_std: float) -> tuple[Tensor, Tensor, Tensor]:
    """slicing.slice_at of rows `index` (distinct, int64; None: all) of the parameters,
    gathered inside the op: its gradients come back full-size [N,...], zero elsewhere."""
    if index is not None:
        index = index.to(torch.int64).contiguous()
    return _Slice4D.apply(xyz, times, log_scales, q_left, q_right, index, float(t),
                          float(min_std))


def cull_index(times: Tensor, log_scales: Tensor, q_left: Tensor, q_right: Tensor, t: float,
               min_std: float, cull: float) -> Tensor:
    """Indices [K] (int64, ascending) of the Gaussians with p(t) >= cull, p from the time
    row of R alone (slicing.time_variance, slicing.marginal), in one pass without grad.
    Evaluated in double: it can disagree with the float32 reference only for a Gaussian
    whose p(t) lies within float32 rounding (~1e-6 relative) of `cull`."""
    ls, ql, qr = (x.detach().contiguous() for x in (log_scales, q_left, q_right))
    return cpu_ext.load().slice4d_cull(times.detach(), ls, ql, qr, float(t), float(min_std),
                                       float(cull))
