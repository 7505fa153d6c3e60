"""Photometric losses on static pixels only (paper §3.3): masked L1 and masked D-SSIM.

A pixel outside the static mask neither helps nor hurts: it gets zero weight in the L1
mean, and it is left out of the local SSIM statistics of its neighbours (normalised
convolution: every window mean is taken over the static pixels of the window only), so
the loss, and every gradient, is the same whatever the masked pixels hold, in the
ground truth and in the render. With an all-ones mask, `masked_ssim_map` is the usual
SSIM (11x11 Gaussian window, sigma 1.5, C1 = 0.01^2, C2 = 0.03^2) on interior pixels;
near the border it averages over the part of the window inside the image instead of
padding with zeros as 3DGS does.

Images are float [H,W,3] (or [B,H,W,3]) in [0,1]; masks (weights) [H,W] (or [B,H,W])
in [0,1], 1 = static (supervised).
"""
from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

from ..raster import cpu_ext

SSIM_SIGMA = 1.5
SSIM_RADIUS = 5
SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2
# Windows holding less static weight than this (as a fraction of the full window) give
# no SSIM term: their statistics would rest on one or two pixels.
MIN_WINDOW_WEIGHT = 0.05


def _as_batch(img: Tensor, weight: Tensor) -> tuple[Tensor, Tensor]:
    """[B,3,H,W] images and [B,1,H,W] weights from [H,W,3] / [B,H,W,3] and [H,W] / [B,H,W]."""
    if img.dim() == 3:
        img = img[None]
    if weight.dim() == 2:
        weight = weight[None]
    return img.permute(0, 3, 1, 2), weight[:, None].to(img.dtype)


def _window(dtype: torch.dtype, device: torch.device) -> Tensor:
    x = torch.arange(-SSIM_RADIUS, SSIM_RADIUS + 1, dtype=torch.float64)
    w = torch.exp(-(x * x) / (2 * SSIM_SIGMA ** 2))
    return (w / w.sum()).to(dtype=dtype, device=device)


_KERNELS: dict = {}


def _kernels(channels: int, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """The 1-D window as depthwise conv2d weights along W ([C,1,1,11]) and H ([C,1,11,1])."""
    key = (channels, dtype, device)
    if key not in _KERNELS:
        w = _window(dtype, device)
        _KERNELS[key] = (w.view(1, 1, 1, -1).expand(channels, 1, 1, -1).contiguous(),
                         w.view(1, 1, -1, 1).expand(channels, 1, -1, 1).contiguous())
    return _KERNELS[key]


def _blur(x: Tensor) -> Tensor:
    """Separable 11x11 Gaussian blur of [B,C,H,W] with zero padding (the 'same' size). On
    the CPU the compiled kernel's loops (raster/kernel/blur.h: ~5x faster than PyTorch's
    depthwise conv2d at 480x270, where the four blurs were 70 % of the loss); elsewhere,
    or without a compiler, two depthwise 1-D convolutions, O(HW) per channel. (A
    banded-matrix product, O(HW(H+W)), was measured 1.3x faster at 128x72 but 2.5x slower
    at 384x216 and 5-10x at 960x540.)"""
    if x.device.type == "cpu" and not x.requires_grad:
        ext = cpu_ext.load()
        if ext is not None:
            return ext.blur_separable(x.contiguous(), _taps(x.dtype))
    return _blur_conv(x)


@functools.lru_cache(maxsize=None)
def _taps(dtype: torch.dtype) -> Tensor:
    """The 1-D window on the CPU, for the compiled blur."""
    return _window(dtype, torch.device("cpu")).contiguous()


def _blur_conv(x: Tensor) -> Tensor:
    """_blur by two depthwise conv2d calls (any device, differentiable)."""
    kw, kh = _kernels(x.shape[1], x.dtype, x.device)
    x = torch.nn.functional.conv2d(x, kw, padding=(0, SSIM_RADIUS), groups=x.shape[1])
    return torch.nn.functional.conv2d(x, kh, padding=(SSIM_RADIUS, 0), groups=x.shape[1])


class _MaskedSSIM(torch.autograd.Function):
    """The masked SSIM map with its gradient in closed form (as fused-ssim does on CUDA):
    autograd through the ~40 elementwise ops of the map spent most of a step's loss time
    moving [B,3,H,W] temporaries. SSIM_q depends on x only through the window statistics
    mx, sxx, sxy at q, so dL/dx_p = m_p [B(g dS/dmx / N) + 2 x_p B(g dS/dsxx / N)
    + y_p B(g dS/dsxy / N)](p), with B the blur (its own adjoint: a symmetric kernel with
    zero padding) and N the window's static weight: one more 9-channel blur in backward."""

    @staticmethod
    def forward(ctx, x: Tensor, y: Tensor, m: Tensor) -> tuple[Tensor, Tensor]:
        C = x.shape[1]
        # the window weight and the five statistics' inputs in one buffer, blurred by one
        # call (each convolution call has a fixed cost of about a channel's): [B,5C+1,H,W]
        v = torch.empty((x.shape[0], 5 * C + 1) + x.shape[2:], dtype=x.dtype, device=x.device)
        mx_, my_ = torch.mul(m, x, out=v[:, :C]), torch.mul(m, y, out=v[:, C:2 * C])
        torch.mul(mx_, x, out=v[:, 2 * C:3 * C])
        torch.mul(my_, y, out=v[:, 3 * C:4 * C])
        torch.mul(mx_, y, out=v[:, 4 * C:5 * C])
        v[:, 5 * C:] = m
        blurred = _blur(v)
        norm = blurred[:, 5 * C:]                       # static weight in each window
        inv = norm.clamp_min(1e-6).reciprocal_()
        a, b, sxx, syy, sxy = blurred[:, :5 * C].mul_(inv).split(C, 1)
        ab = a * b
        aa_bb = torch.addcmul(b * b, a, a)
        A = (2 * ab).add_(SSIM_C1)                               # luminance numerator
        Bc = (sxy - ab).mul_(2).add_(SSIM_C2)                    # contrast-structure numerator
        Cd = aa_bb + SSIM_C1
        D = (sxx + syy).sub_(aa_bb).add_(SSIM_C2)
        S = (A * Bc).div_(Cd * D)
        ctx.save_for_backward(x, y, m, inv, a, b, A, Bc, Cd, D, S)
        ctx.mark_non_differentiable(norm)
        return S.mean(1), norm[:, 0]

    @staticmethod
    def backward(ctx, grad: Tensor, _grad_norm: Tensor):
        x, y, m, inv, a, b, A, Bc, Cd, D, S = ctx.saved_tensors
        C = x.shape[1]
        g = (inv * grad[:, None]).mul_(1.0 / C) * S            # dL/dS_c / N, times S
        v = torch.empty((x.shape[0], 3 * C) + x.shape[2:], dtype=x.dtype, device=x.device)
        rBc, rD = Bc.reciprocal(), D.reciprocal()
        # dS/dmx = S (2b (1/A - 1/Bc) + 2a (1/D - 1/Cd)), dS/dsxx = -S/D, dS/dsxy = 2S/Bc
        d_a = A.reciprocal().sub_(rBc).mul_(b)
        d_a.addcmul_(a, rD - Cd.reciprocal())
        torch.mul(d_a.mul_(2), g, out=v[:, :C])
        torch.mul(g, rD, out=v[:, C:2 * C]).neg_()
        torch.mul(g, rBc, out=v[:, 2 * C:]).mul_(2)
        q_a, q_xx, q_xy = _blur(v).split(C, 1)
        dx = torch.addcmul(q_a, x, q_xx, value=2.0).addcmul_(y, q_xy).mul_(m)
        return dx, None, None


def masked_ssim_map(pred: Tensor, gt: Tensor, weight: Tensor) -> tuple[Tensor, Tensor]:
    """SSIM map over static pixels, and where it is defined.

    pred, gt [H,W,3] or [B,H,W,3]; weight [H,W] or [B,H,W] (1 = static).
    Returns (ssim [B,H,W] averaged over channels, valid [B,H,W] float: the pixel is static
    and its window holds at least MIN_WINDOW_WEIGHT of static weight). Differentiable in
    `pred` only (the ground truth and the weights are data).
    """
    if gt.requires_grad or weight.requires_grad:
        raise ValueError("masked_ssim_map: only pred may require a gradient")
    x, m = _as_batch(pred, weight)
    y, _ = _as_batch(gt, weight)
    smap, norm = _MaskedSSIM.apply(x, y, m)
    valid = (m[:, 0] > 0) & (norm >= MIN_WINDOW_WEIGHT)
    return smap, valid.to(x.dtype) * m[:, 0]


def masked_l1(pred: Tensor, gt: Tensor, weight: Tensor) -> Tensor:
    """Mean |pred - gt| over static pixels (and channels); 0 when nothing is static."""
    x, m = _as_batch(pred, weight)
    y, _ = _as_batch(gt, weight)
    per_pixel = (x - y).abs().mean(1, keepdim=True)
    return (per_pixel * m).sum() / m.sum().clamp_min(1e-12)


def masked_dssim(pred: Tensor, gt: Tensor, weight: Tensor) -> Tensor:
    """1 - mean SSIM over static pixels (3DGS's D-SSIM term, without the /2)."""
    smap, valid = masked_ssim_map(pred, gt, weight)
    return 1.0 - (smap * valid).sum() / valid.sum().clamp_min(1e-12)


def photometric_loss(pred: Tensor, gt: Tensor, weight: Tensor,
                     ssim_lambda: float = 0.2) -> tuple[Tensor, dict[str, float]]:
    """(1 - lambda) L1 + lambda D-SSIM on static pixels (3DGS; the paper's Eq. 8 with the
    weights in 3DGS's order). Returns the loss and its parts as floats (for the log)."""
    l1 = masked_l1(pred, gt, weight)
    if ssim_lambda > 0:
        dssim = masked_dssim(pred, gt, weight)
        loss = (1.0 - ssim_lambda) * l1 + ssim_lambda * dssim
        d = float(dssim.detach())
    else:
        loss, d = l1, math.nan
    return loss, {"l1": float(l1.detach()), "dssim": d}


def masked_psnr(pred: Tensor, gt: Tensor, weight: Tensor) -> float:
    """PSNR (dB) over static pixels, for the progress bar: 10 log10(1 / MSE)."""
    x, m = _as_batch(pred.detach(), weight)
    y, _ = _as_batch(gt, weight)
    mse = (((x - y) ** 2).mean(1, keepdim=True) * m).sum() / m.sum().clamp_min(1e-12)
    return float(10.0 * torch.log10(1.0 / mse.clamp_min(1e-12)))
