"""`rasterize`: the one face of the Gaussian rasteriser (modelled on gsplat.rasterization)."""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ..errors import DshgsError
from .sh import eval_sh, num_sh_bases
from . import cpu

RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")
BACKENDS = ("auto", "cpu", "gsplat")


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise DshgsError(f"rasterize: {msg}")


def select_backend(backend: str, device: torch.device) -> str:
    """'cpu' or 'gsplat'. auto: gsplat for CUDA tensors when gsplat imports, else cpu."""
    _check(backend in BACKENDS, f"backend={backend!r}; use one of {BACKENDS}")
    if backend != "auto":
        return backend
    if device.type == "cuda":
        try:
            import gsplat  # noqa: F401
            return "gsplat"
        except ImportError:
            return "cpu"
    return "cpu"


def rasterize(
    means: Tensor,
    quats: Tensor | None,
    scales: Tensor | None,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    sh_degree: int | None = None,
    backgrounds: Tensor | None = None,
    covars: Tensor | None = None,
    render_mode: str = "RGB",
    backend: str = "auto",
    eps2d: float = 0.3,
) -> tuple[Tensor, Tensor, dict[str, Any]]:
    """Render 3D Gaussians into C pinhole cameras, differentiably.

    Args:
        means: [N,3] world positions.
        quats: [N,4] rotations as quaternions (w, x, y, z), any norm (normalised here);
            None when `covars` is given.
        scales: [N,3] standard deviations along the rotated axes (already activated,
            i.e. exp of the log-scales); None when `covars` is given.
        opacities: [N] (or [C,N]) in [0,1] (already activated, i.e. sigmoid).
        colors: [N,D] or [C,N,D] per-Gaussian features (D = 3 for RGB), or with
            `sh_degree` SH coefficients [N,K,3], K >= (sh_degree+1)^2, evaluated towards
            each camera as 3DGS does: max(SH(dir) + 0.5, 0), dir = mean - camera centre.
        viewmats: [C,4,4] world_to_camera (OpenCV axes: x right, y down, z forward).
        Ks: [C,3,3] intrinsics in COLMAP's pixel convention: a point projecting to
            (u, v) = (fx x/z + cx, fy y/z + cy) is evaluated against pixel centres
            (i + 0.5, j + 0.5), so a centred principal point is (W/2, H/2). gsplat uses
            the same convention (it samples at pixel index + 0.5).
        width, height: image size in pixels.
        near_plane, far_plane: Gaussians with camera depth z outside (near, far) are culled.
        sh_degree: degree (0..3) of the SH to evaluate, or None for plain colours.
        backgrounds: [C,D'] colour behind the Gaussians (D' = the colour channels),
            composited as colour + (1 - alpha) * background.
        covars: [N,3,3] world covariances used instead of quats/scales.
        render_mode: "RGB" | "D" | "ED" | "RGB+D" | "RGB+ED". D is the alpha-weighted
            camera depth, ED = D / alpha (expected depth), appended as the last channel.
        backend: "auto" (gsplat for CUDA tensors when available, else cpu) | "cpu" (ours:
            compiled C++ kernel, or the PyTorch compositor; env DSHGS_RASTER) | "gsplat".
        eps2d: low-pass filter added to the 2D covariance diagonal (pixels^2).

    Compositing rules (3DGS): alpha = min(0.99, opacity * exp(-0.5 d^T conic d)),
    contributions with alpha < 1/255 are skipped, and a pixel stops before the Gaussian
    that would bring its transmittance below 1e-4; Gaussians are sorted by camera depth
    per 16x16 tile.

    Returns:
        colors [C,H,W,D_out] (float, same dtype as means), alphas [C,H,W,1], and meta:
        "means2d" [C,N,2] projected means (retains grad: its gradient drives
        densification), "radii" [C,N,2] int32 bounding-box half-sizes (0 = culled),
        "depths" [C,N], "conics" [C,N,3], "opacities" [C,N], "visible" [C,N] bool,
        "gaussian_ids" None (dense layout), "width", "height", "n_cameras",
        "tile_size" 16, "backend" ("cpu-cpp" | "cpu-torch" | "gsplat").
    """
    _check(render_mode in RENDER_MODES, f"render_mode={render_mode!r}; use one of {RENDER_MODES}")
    _check(means.dim() == 2 and means.shape[-1] == 3, f"means must be [N,3], got {tuple(means.shape)}")
    N = means.shape[0]
    _check(viewmats.dim() == 3 and viewmats.shape[1:] == (4, 4), "viewmats must be [C,4,4]")
    C = viewmats.shape[0]
    _check(Ks.shape == (C, 3, 3), f"Ks must be [C,3,3] with C={C}, got {tuple(Ks.shape)}")
    _check(int(width) > 0 and int(height) > 0, f"width/height must be positive, got {width}x{height}")
    if covars is None:
        _check(quats is not None and scales is not None, "give quats and scales, or covars")
        _check(quats.shape == (N, 4), f"quats must be [N,4], got {tuple(quats.shape)}")
        _check(scales.shape == (N, 3), f"scales must be [N,3], got {tuple(scales.shape)}")
    else:
        _check(covars.shape == (N, 3, 3), f"covars must be [N,3,3], got {tuple(covars.shape)}")
    _check(opacities.shape in ((N,), (C, N)), f"opacities must be [N] or [C,N], got {tuple(opacities.shape)}")
    if sh_degree is not None:
        _check(colors.dim() == 3 and colors.shape[0] == N and colors.shape[-1] == 3
               and colors.shape[1] >= num_sh_bases(sh_degree),
               f"SH colors must be [N,K>={num_sh_bases(sh_degree)},3] for sh_degree={sh_degree}, "
               f"got {tuple(colors.shape)}")
    else:
        _check(colors.dim() in (2, 3) and colors.shape[-2] == N and
               (colors.dim() == 2 or colors.shape[0] == C),
               f"colors must be [N,D] or [C,N,D], got {tuple(colors.shape)}")

    chosen = select_backend(backend, means.device)
    if chosen == "gsplat":
        return _rasterize_gsplat(means, quats, scales, opacities, colors, viewmats, Ks, width,
                                 height, near_plane, far_plane, sh_degree, backgrounds, covars,
                                 render_mode, eps2d)

    dtype = means.dtype
    impl = cpu.implementation(means.device)
    proj = cpu.project(means, covars, opacities.to(dtype), viewmats.to(dtype), Ks.to(dtype),
                       int(width), int(height), near_plane, far_plane, eps2d, impl,
                       quats=None if quats is None else quats.to(dtype),
                       scales=None if scales is None else scales.to(dtype))

    if sh_degree is not None:
        campos = torch.linalg.inv(viewmats.detach())[:, :3, 3]  # [C,3]
        dirs = means[None] - campos[:, None]  # [C,N,3]
        feats = torch.clamp_min(eval_sh(sh_degree, colors[None], dirs) + 0.5, 0.0)
    else:
        feats = colors if colors.dim() == 3 else colors[None].expand(C, -1, -1)
    feats = feats.to(dtype)
    if render_mode in ("RGB+D", "RGB+ED"):
        feats = torch.cat([feats, proj.depths[..., None]], -1)
    elif render_mode in ("D", "ED"):
        feats = proj.depths[..., None]
    op = opacities if opacities.dim() == 2 else opacities[None].expand(C, -1)

    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    out, alphas = cpu.composite(means2d, proj.conics, feats.contiguous(), op.contiguous(),
                                proj.radii, proj.depths, int(width), int(height), impl=impl)
    out = _finish(out, alphas, backgrounds, render_mode)
    meta = dict(means2d=means2d, radii=proj.radii, depths=proj.depths, conics=proj.conics,
                opacities=op, visible=proj.valid, gaussian_ids=None, width=int(width),
                height=int(height), n_cameras=C, tile_size=16, backend=f"cpu-{impl}")
    return out, alphas, meta


def _finish(out: Tensor, alphas: Tensor, backgrounds: Tensor | None, render_mode: str) -> Tensor:
    """Background behind the colour channels; expected depth = depth / alpha."""
    has_depth = render_mode != "RGB"
    if backgrounds is not None and render_mode != "D" and render_mode != "ED":
        n_col = out.shape[-1] - (1 if has_depth else 0)
        _check(backgrounds.shape == (out.shape[0], n_col),
               f"backgrounds must be [C,{n_col}], got {tuple(backgrounds.shape)}")
        bg = backgrounds.to(out.dtype)[:, None, None, :] * (1.0 - alphas)
        col = out[..., :n_col] + bg
        out = torch.cat([col, out[..., n_col:]], -1) if has_depth else col
    if render_mode in ("ED", "RGB+ED"):
        depth = out[..., -1:] / alphas.clamp_min(1e-10)
        out = torch.cat([out[..., :-1], depth], -1)
    return out


def _rasterize_gsplat(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                      near_plane, far_plane, sh_degree, backgrounds, covars, render_mode, eps2d):
    try:
        import gsplat
    except ImportError as exc:
        raise DshgsError("backend='gsplat' needs the gsplat package (pip install -e '.[gpu]'); "
                         "or use backend='cpu'") from exc
    _check(means.device.type == "cuda", "backend='gsplat' needs CUDA tensors; use backend='cpu'")
    if covars is not None:
        quats = scales = None
    out, alphas, meta = gsplat.rasterization(
        means, quats, scales, opacities, colors, viewmats, Ks, int(width), int(height),
        near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, sh_degree=sh_degree,
        backgrounds=backgrounds, render_mode=render_mode, covars=covars, packed=False,
        rasterize_mode="classic")
    meta = dict(meta)
    radii = meta.get("radii")
    if radii is not None and radii.dim() == 2:  # older gsplat: one radius per Gaussian
        radii = radii[..., None].expand(*radii.shape, 2)
    meta.update(radii=radii, visible=(radii > 0).all(-1), gaussian_ids=None,
                width=int(width), height=int(height), n_cameras=viewmats.shape[0],
                backend="gsplat")
    return out, alphas, meta
