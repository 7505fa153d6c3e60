"""EWA projection of 3D Gaussians into pinhole cameras (PyTorch autograd).

Follows gsplat's `fully_fused_projection` (pinhole): world -> camera with a
world_to_camera [4,4], perspective Jacobian evaluated at the mean with x/z and y/z
clamped to 1.3x the field of view (keeps the Jacobian bounded for Gaussians far outside
the image), 2D covariance J W Sigma W^T J^T plus the low-pass eps2d * I, conic = its
inverse, and an opacity-aware per-axis bounding box radius
    extend = min(3.33, sqrt(2 ln(255 opacity))),  r_x = ceil(extend * sqrt(cov2d_xx)).
Every pixel outside that box has alpha < 1/255 (the Mahalanobis distance is at least
|dx| / sigma_x), so culling by the box never changes an image.

Pixel convention: K is in COLMAP's convention, `u = fx x / z + cx`, with pixel (i, j)'s
centre at (i + 0.5, j + 0.5).

Numerical safety: Gaussians that are culled (behind the near plane, beyond the far plane,
non-finite, degenerate) have their inputs replaced by harmless values *before* any
division, so that neither the forward nor the backward can produce NaN/Inf for them.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

ALPHA_MIN = 1.0 / 255.0


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices [...,3,3] from quaternions [...,4] (w, x, y, z), not necessarily
    unit. Norms below 1e-12 are treated as 1e-12 so that a (nearly) zero quaternion gives
    a bounded gradient instead of NaN."""
    q = quats * torch.rsqrt((quats * quats).sum(-1, keepdim=True).clamp_min(1e-24))
    w, x, y, z = q.unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return R.reshape(quats.shape[:-1] + (3, 3))


def covariance_from_quat_scale(quats: Tensor, scales: Tensor) -> Tensor:
    """Sigma = R S S^T R^T, [N,3,3], from quats [N,4] (wxyz) and scales [N,3] (std devs).

    Written with broadcasting instead of batched 3x3 matmuls, which are slow on the CPU."""
    M = quat_to_rotmat(quats) * scales[..., None, :]
    return (M[..., :, None, :] * M[..., None, :, :]).sum(-1)


@dataclass
class Projected:
    """Per camera and Gaussian ([C,N,...]): what the compositor needs, plus culling info.

    means2d [C,N,2] pixels (COLMAP convention), conics [C,N,3] (a, b, c) of the inverse
    2D covariance [[a, b], [b, c]], depths [C,N] camera z, radii [C,N,2] int32 half-sizes
    of the bounding box in pixels (0 = culled), valid [C,N] bool (radii > 0).
    """

    means2d: Tensor
    conics: Tensor
    depths: Tensor
    radii: Tensor
    valid: Tensor
    means_cam: Tensor


def project(
    means: Tensor,  # [N,3]
    covars: Tensor,  # [N,3,3]
    opacities: Tensor,  # [N] or [C,N], in [0, 1]
    viewmats: Tensor,  # [C,4,4] world_to_camera
    Ks: Tensor,  # [C,3,3]
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
) -> Projected:
    R = viewmats[:, :3, :3]
    t = viewmats[:, :3, 3]
    means_c = torch.einsum("cij,nj->cni", R, means) + t[:, None, :]  # [C,N,3]
    # symmetrise so that the gradient w.r.t. a user-given covariance is symmetric too
    covars = 0.5 * (covars + covars.transpose(-1, -2))
    covars = torch.where(torch.isfinite(covars), covars, torch.zeros_like(covars))

    x, y, z = means_c.unbind(-1)
    in_depth = (z > near_plane) & (z < far_plane) & torch.isfinite(means_c).all(-1)
    z_safe = torch.where(in_depth, z, torch.ones_like(z))
    x_safe = torch.where(in_depth, x, torch.zeros_like(x))
    y_safe = torch.where(in_depth, y, torch.zeros_like(y))

    fx = Ks[:, 0, 0, None]
    fy = Ks[:, 1, 1, None]
    cx = Ks[:, 0, 2, None]
    cy = Ks[:, 1, 2, None]
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    inv_z = 1.0 / z_safe
    tx = z_safe * torch.maximum(torch.minimum(x_safe * inv_z, lim_x_pos), -lim_x_neg)
    ty = z_safe * torch.maximum(torch.minimum(y_safe * inv_z, lim_y_pos), -lim_y_neg)
    # rows of T = J R (the Jacobian J = [[fx/z, 0, -fx tx/z^2], [0, fy/z, -fy ty/z^2]]),
    # so that cov2d = T Sigma T^T, all by broadcasting (no batched 3x3 matmuls)
    j00, j02 = fx * inv_z, -fx * tx * inv_z * inv_z
    j11, j12 = fy * inv_z, -fy * ty * inv_z * inv_z
    T0 = j00[..., None] * R[:, None, 0, :] + j02[..., None] * R[:, None, 2, :]  # [C,N,3]
    T1 = j11[..., None] * R[:, None, 1, :] + j12[..., None] * R[:, None, 2, :]
    S_T0 = (covars[None] * T0[..., None, :]).sum(-1)  # Sigma T0, [C,N,3]
    S_T1 = (covars[None] * T1[..., None, :]).sum(-1)
    cov00 = (T0 * S_T0).sum(-1)
    cov11 = (T1 * S_T1).sum(-1)
    cov01 = (T1 * S_T0).sum(-1)
    means2d = torch.stack([fx * x_safe * inv_z + cx, fy * y_safe * inv_z + cy], -1)

    c00 = cov00 + eps2d
    c11 = cov11 + eps2d
    c01 = cov01
    det = c00 * c11 - c01 * c01
    ok = in_depth & torch.isfinite(det) & (det > 0) & torch.isfinite(means2d).all(-1)
    ok = ok & torch.isfinite(c00) & torch.isfinite(c11)
    det_safe = torch.where(ok, det, torch.ones_like(det))
    c00s = torch.where(ok, c00, torch.ones_like(c00))
    c11s = torch.where(ok, c11, torch.ones_like(c11))
    c01s = torch.where(ok, c01, torch.zeros_like(c01))
    conics = torch.stack([c11s / det_safe, -c01s / det_safe, c00s / det_safe], -1)
    ok = ok & torch.isfinite(conics).all(-1)

    with torch.no_grad():
        op = opacities.detach()
        op = op.expand(z.shape) if op.dim() == 1 else op
        ok = ok & (op >= ALPHA_MIN)
        extend = torch.sqrt(2.0 * torch.log(op.clamp_min(ALPHA_MIN) / ALPHA_MIN)).clamp_max(3.33)
        rx = torch.ceil(extend * torch.sqrt(c00s.detach()))
        ry = torch.ceil(extend * torch.sqrt(c11s.detach()))
        m2 = means2d.detach()
        inside = (m2[..., 0] + rx > 0) & (m2[..., 0] - rx < width)
        inside &= (m2[..., 1] + ry > 0) & (m2[..., 1] - ry < height)
        ok = ok & inside & (rx > 0) & (ry > 0)
        # int32 is plenty: a box wider than 2^30 pixels is clipped to the image anyway.
        radii = torch.stack([rx, ry], -1).clamp(0, 2**30)
        radii = torch.where(ok[..., None], radii, torch.zeros_like(radii)).to(torch.int32)
    return Projected(means2d=means2d, conics=conics, depths=z, radii=radii, valid=ok,
                     means_cam=means_c)
