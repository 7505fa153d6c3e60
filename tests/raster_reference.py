"""Dense float64 reference rasteriser, for the tests only.

Every Gaussian is evaluated at every pixel centre (no tiles, no bounding boxes), each
pixel's Gaussians are sorted by camera depth, and the 3DGS rules are applied:
alpha = min(0.99, o exp(power)), skip alpha < 1/255 (or power > 0), stop before the
Gaussian that would bring T below 1e-4. Written independently of lib/dshgs/raster
(same formulas, different code) and differentiated by autograd.
"""
from __future__ import annotations

import torch

ALPHA_MIN = 1.0 / 255.0


def quat_scale_covar(quats, scales):
    q = quats / torch.sqrt((quats ** 2).sum(-1, keepdim=True).clamp_min(1e-24))
    w, x, y, z = q.unbind(-1)
    R = torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)
    S = torch.diag_embed(scales)
    M = R @ S
    return M @ M.transpose(-1, -2)


def project_one(means, covars, viewmat, K, W, H, near, far, eps2d):
    """Returns means2d [N,2], conic [N,2,2], depth [N], valid [N] for one camera."""
    Rw, t = viewmat[:3, :3], viewmat[:3, 3]
    pc = means @ Rw.T + t
    cov_c = Rw @ covars @ Rw.T
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    valid = (z > near) & (z < far)
    zs = torch.where(valid, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tanx, tany = 0.5 * W / fx, 0.5 * H / fy
    xz = torch.clamp(x / zs, -(cx / fx + 0.3 * tanx), (W - cx) / fx + 0.3 * tanx)
    yz = torch.clamp(y / zs, -(cy / fy + 0.3 * tany), (H - cy) / fy + 0.3 * tany)
    J = torch.zeros(means.shape[0], 2, 3, dtype=means.dtype)
    J[:, 0, 0] = fx / zs
    J[:, 0, 2] = -fx * xz / zs
    J[:, 1, 1] = fy / zs
    J[:, 1, 2] = -fy * yz / zs
    cov2 = J @ cov_c @ J.transpose(-1, -2) + eps2d * torch.eye(2, dtype=means.dtype)
    cov2 = 0.5 * (cov2 + cov2.transpose(-1, -2))
    conic = torch.linalg.inv(cov2)
    m2 = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)
    return m2, conic, z, valid


def render_reference(means, quats, scales, opacities, colors, viewmat, K, W, H,
                     near=0.01, far=1e10, eps2d=0.3, covars=None):
    """float64 dense render for one camera. colors [N,D]. Returns (image [H,W,D],
    alpha [H,W,1], info) where info["margin"] is the smallest relative distance of any
    evaluated alpha to the 1/255 skip or the 0.99 clamp, and of any transmittance test
    to 1e-4: a scene with a tiny margin can flip a discrete decision between float32 and
    float64 and should not be used to compare the two."""
    if covars is None:
        covars = quat_scale_covar(quats, scales)
    m2, conic, depth, valid = project_one(means, covars, viewmat, K, W, H, near, far, eps2d)
    valid = valid & (opacities >= ALPHA_MIN)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=means.dtype) + 0.5,
                            torch.arange(W, dtype=means.dtype) + 0.5, indexing="ij")
    pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)  # [P,2]
    order = torch.argsort(depth.detach(), stable=True)
    order = order[valid[order]]
    d = m2[order][None, :, :] - pix[:, None, :]  # [P,n,2]
    cn = conic[order]
    power = -0.5 * (cn[None, :, 0, 0] * d[..., 0] ** 2 + cn[None, :, 1, 1] * d[..., 1] ** 2) \
        - cn[None, :, 0, 1] * d[..., 0] * d[..., 1]
    raw = opacities[order][None, :] * torch.exp(torch.clamp(power, min=-60.0, max=0.0))  # no denormals (slow)
    alpha = torch.clamp(raw, max=0.99)
    keep = (power <= 0) & (alpha >= ALPHA_MIN)
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    T_after = torch.cumprod(1 - alpha, -1)
    incl = T_after >= 1e-4
    f = torch.where(incl, 1 - alpha, torch.ones_like(alpha))
    T_before = torch.cat([torch.ones_like(f[:, :1]), torch.cumprod(f, -1)[:, :-1]], -1)
    w = torch.where(incl, alpha * T_before, torch.zeros_like(alpha))
    img = (w @ colors[order]).reshape(H, W, -1)
    acc = w.sum(-1).reshape(H, W, 1)
    with torch.no_grad():
        rawd = raw.detach()
        m = [torch.tensor(1.0, dtype=means.dtype)]
        if rawd.numel():
            m.append((rawd / ALPHA_MIN - 1).abs().min())
            m.append((rawd / 0.99 - 1).abs().min())
            m.append((T_after.detach()[keep] / 1e-4 - 1).abs().min() if keep.any() else m[0])
        info = {"margin": float(min(mm.item() for mm in m)), "n_pairs": int(keep.sum())}
    return img, acc, info
