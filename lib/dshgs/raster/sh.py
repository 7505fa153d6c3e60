"""Real spherical harmonics up to degree 3, with the constants and sign conventions of
3DGS (`utils/sh_utils.py`) and gsplat (`spherical_harmonics`), so coefficients trained
here render the same in those viewers.

Coefficients are [..., K, 3] with K = (degree + 1)^2 and index 0 the DC term;
`eval_sh` returns the raw value, to which renderers add 0.5 and clamp at 0.
"""
from __future__ import annotations

import torch
from torch import Tensor

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
      -1.0925484305920792, 0.5462742152960396)
C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
      -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def num_sh_bases(degree: int) -> int:
    """K = (degree + 1)^2."""
    return (degree + 1) ** 2


def degree_from_bases(k: int) -> int:
    """Inverse of `num_sh_bases`; raises ValueError if k is not a square."""
    d = int(round(k ** 0.5)) - 1
    if (d + 1) ** 2 != k:
        raise ValueError(f"{k} SH coefficients is not (degree+1)^2")
    return d


def rgb_to_sh(rgb: Tensor) -> Tensor:
    """DC coefficient that renders as `rgb` (in [0,1]): (rgb - 0.5) / C0."""
    return (rgb - 0.5) / C0


def sh_to_rgb(sh0: Tensor) -> Tensor:
    return sh0 * C0 + 0.5


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """The real SH basis of `degree` at directions dirs [...,3] (need not be unit): [..., K],
    K = (degree + 1)^2, in 3DGS's order and signs."""
    ones = torch.full_like(dirs[..., 0], C0)
    if degree == 0:
        return ones[..., None]
    d = dirs * torch.rsqrt((dirs * dirs).sum(-1, keepdim=True).clamp_min(1e-24))
    x, y, z = d.unbind(-1)
    b = [ones, -C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        xy, yz, xz = x * y, y * z, x * z
        b += [C2[0] * xy, C2[1] * yz, C2[2] * (2.0 * zz - xx - yy), C2[3] * xz, C2[4] * (xx - yy)]
    if degree >= 3:
        b += [C3[0] * y * (3 * xx - yy), C3[1] * xy * z, C3[2] * y * (4 * zz - xx - yy),
              C3[3] * z * (2 * zz - 3 * xx - 3 * yy), C3[4] * x * (4 * zz - xx - yy),
              C3[5] * z * (xx - yy), C3[6] * x * (xx - 3 * yy)]
    return torch.stack(b, -1)


def eval_sh(degree: int, coeffs: Tensor, dirs: Tensor) -> Tensor:
    """Evaluate SH of `degree` (0..3) at directions dirs [...,3] (need not be unit).

    coeffs [..., K, 3] with K >= (degree+1)^2 (higher bands are ignored), broadcastable
    against dirs[..., None, :]. Returns [..., 3] (without the +0.5 offset).

    One batched product of the basis [..., 1, K] with the coefficients [..., K, 3]: a term
    per coefficient (coeffs[..., k, :] * basis_k, summed) made ~25 elementwise passes over
    [N,3] and, in the backward, one full-size zero tensor per selected coefficient, a third
    of a CPU training step at 120k Gaussians (sh_basis's [N,K] terms are 3x smaller).
    """
    if not 0 <= degree <= 3:
        raise ValueError(f"sh degree must be 0..3, got {degree}")
    k = num_sh_bases(degree)
    if coeffs.shape[-2] < k:
        raise ValueError(f"sh degree {degree} needs {k} coefficients, got {coeffs.shape[-2]}")
    basis = sh_basis(degree, dirs).to(coeffs.dtype)
    c = coeffs if coeffs.shape[-2] == k else coeffs[..., :k, :]
    return torch.matmul(basis[..., None, :], c)[..., 0, :]
