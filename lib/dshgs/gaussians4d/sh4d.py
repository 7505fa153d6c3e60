"""4D spherindrical harmonics (4DGS): spherical harmonics times a cosine time basis.

Coefficients are [N, K * (T + 1), 3] with K = (sh_degree + 1)^2 and T = time_degree,
stored time-block-major as in 4DGS (`eval_shfs_4d`): block k (coefficients k*K .. k*K+K-1)
multiplies cos(2 pi k (t - mu_t) / period). With T = 0 this is plain SH.

At a time t the blocks collapse to ordinary SH coefficients [N, K, 3]
(`coefficients_at`), which the rasterizer evaluates towards each camera (3DGS's
max(SH(dir) + 0.5, 0)), so colour rendering is shared with the static model.
Like 4DGS, the time basis is evaluated at a detached mu_t: the colour does not pull
a Gaussian through time, only the marginal and the slice do.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from ..raster.sh import C0, num_sh_bases


def num_coefficients(sh_degree: int, time_degree: int) -> int:
    """K * (T + 1)."""
    if not 0 <= sh_degree <= 3:
        raise ValueError(f"sh_degree must be 0..3, got {sh_degree}")
    if time_degree < 0:
        raise ValueError(f"time_degree must be >= 0, got {time_degree}")
    return num_sh_bases(sh_degree) * (time_degree + 1)


def time_basis(dt: Tensor, time_degree: int, period: float = 1.0) -> Tensor:
    """cos(2 pi k dt / period) for k = 0..T: [..., T+1] (k = 0 is 1)."""
    k = torch.arange(time_degree + 1, dtype=dt.dtype, device=dt.device)
    return torch.cos((2.0 * math.pi / period) * dt[..., None] * k)


def coefficients_at(sh: Tensor, mu_t: Tensor, t: float | Tensor, sh_degree: int,
                    time_degree: int, period: float = 1.0) -> Tensor:
    """Ordinary SH coefficients [N, K, 3] at time t from 4D ones sh [N, K*(T+1), 3]."""
    K = num_sh_bases(sh_degree)
    if sh.shape[-2] != K * (time_degree + 1):
        raise ValueError(f"4D SH coefficients must be [N,{K * (time_degree + 1)},3] for "
                         f"sh_degree={sh_degree}, time_degree={time_degree}, got {tuple(sh.shape)}")
    if time_degree == 0:
        return sh
    w = time_basis(t - mu_t.detach(), time_degree, period)  # [N, T+1]
    blocks = sh.reshape(sh.shape[0], time_degree + 1, K, 3)
    return (blocks * w[:, :, None, None]).sum(1)


def mean_coefficients(sh: Tensor, mu_t: Tensor, times: Tensor, sh_degree: int,
                      time_degree: int, period: float = 1.0) -> Tensor:
    """Time average over `times` [F] of the SH at each time, [N, K, 3] (used when a 4D
    Gaussian is demoted to a time-invariant 3D one)."""
    K = num_sh_bases(sh_degree)
    if time_degree == 0:
        return sh
    w = time_basis(times[None, :] - mu_t[:, None], time_degree, period).mean(1)  # [N, T+1]
    blocks = sh.reshape(sh.shape[0], time_degree + 1, K, 3)
    return (blocks * w[:, :, None, None]).sum(1)


def rgb_to_dc(rgb: Tensor) -> Tensor:
    """DC coefficient [..., 3] that renders as rgb in [0,1]."""
    return (rgb - 0.5) / C0
