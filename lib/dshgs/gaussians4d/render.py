"""Rendering the layers of the hybrid scene through the core rasterizer, one camera at a time.

- `render_dynamic`: the 4D Gaussians sliced at time t (culled where p(t) < 0.05), and the
  rigid movers posed at that frame (rigid.py), giving the premultiplied dynamic colour
  C_dyn [H,W,3] and its alpha A_dyn [H,W,1].
- `render_static`: the frozen 3D layer, colour and expected depth (camera z).
- `render_joint`: static and sliced dynamic Gaussians in one depth-sorted rasterization;
  an extra colour channel (1 for dynamic Gaussians, 0 for static ones) composites to the
  share of each pixel that dynamic Gaussians paint, which stands in for A_dyn.
- `composite`: the paper's Eq. 7, I = C_dyn + (1 - A_dyn) I_static.

Colours are evaluated here from SH towards the camera centre (3DGS: max(SH + 0.5, 0)),
so both layers share one rule and the joint mode can carry the extra channel.
Cameras: viewmat [4,4] world_to_camera in the Gaussians' frame, K [3,3] COLMAP convention.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ..raster.sh import degree_from_bases, eval_sh
from ..raster import rasterize
from .model import Gaussians4D
from .static_layer import StaticLayer

if TYPE_CHECKING:
    from .rigid import RigidLayer


def camera_center(viewmat: Tensor) -> Tensor:
    """Camera centre [3] of a world_to_camera [4,4]: -R^T t."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    return -(R.transpose(0, 1) @ t)


def shade(sh: Tensor, means: Tensor, center: Tensor) -> Tensor:
    """Colours [N,3] of SH coefficients sh [N,K,3] seen from `center` [3]."""
    deg = degree_from_bases(sh.shape[1])
    return torch.clamp_min(eval_sh(deg, sh, means - center) + 0.5, 0.0)


def raster_sliced(means, covars, opacities, colors, viewmat, K, width, height, backend, mode="RGB"):
    """Rasterize 3D Gaussians given by covariances (a slice of the 4D ones, or the static
    layer), one camera: (colors [1,H,W,D], alphas [1,H,W,1], meta)."""
    return rasterize(means, None, None, opacities, colors, viewmat[None], K[None], width,
                     height, covars=covars, render_mode=mode, backend=backend)


def with_rigid(s: dict, rigid: "RigidLayer | None", t: float, frame: int | None) -> tuple[dict, int]:
    """The 4D slice `s` with the rigid layer's posed Gaussians appended (after the slice's M
    rows, which stay first for the densification's index): (the joined means, covars,
    opacities, sh, plus "rigid_index" into the rigid layer; M). `frame`: the training frame
    (its pose exactly), else the pose at time t (interpolated between frames)."""
    m = int(s["index"].numel())
    if rigid is None or len(rigid) == 0:
        return {**s, "rigid_index": torch.zeros(0, dtype=torch.long)}, m
    r = rigid.at_frame(frame) if frame is not None else rigid.at_time(t)
    k = max(s["sh"].shape[1], r["sh"].shape[1])
    pad = lambda sh: torch.cat([sh, sh.new_zeros(len(sh), k - sh.shape[1], 3)], 1)  # noqa: E731
    out = {key: torch.cat([s[key], r[key]]) for key in ("means", "covars", "opacities")}
    out.update(sh=torch.cat([pad(s["sh"]), pad(r["sh"])]), index=s["index"], rigid_index=r["index"])
    return out, m


def slice_with_rigid(model: Gaussians4D, t: float) -> dict:
    """What the dynamic layer draws at normalised time t: the 4D slice and the model's rigid
    movers (Gaussians4D.rigid) posed at t, joined (means, covars, opacities, sh [M+R,K,3])."""
    return with_rigid(model.at_time(t), model.rigid, t, None)[0]


def render_dynamic(model: Gaussians4D, t: float, viewmat: Tensor, K: Tensor, width: int,
                   height: int, backend: str = "auto", rigid=None, frame: int | None = None) -> dict:
    """{"color" [H,W,3] premultiplied C_dyn, "alpha" [H,W,1], "means2d" [1,M+R,2] (grad
    retained; the M sliced 4D Gaussians first), "radii" [M,2], "index" [M] into the model,
    "rigid_index" [R] into `rigid` (a RigidLayer: rigid movers drawn with the slice, posed at
    `frame`, else at time t)}."""
    s, m = with_rigid(model.at_time(t), rigid if rigid is not None else model.rigid, t, frame)
    dev = viewmat.device
    if s["means"].shape[0] == 0:
        z = torch.zeros(height, width, 3, device=dev)
        return {"color": z, "alpha": z[..., :1], "means2d": None,
                "radii": torch.zeros(0, 2, dtype=torch.int32), "index": s["index"],
                "rigid_index": s["rigid_index"], "rigid_radii": torch.zeros(0, 2, dtype=torch.int32)}
    colors = shade(s["sh"], s["means"], camera_center(viewmat))
    img, alpha, meta = raster_sliced(s["means"], s["covars"], s["opacities"], colors, viewmat, K,
                               width, height, backend)
    return {"color": img[0], "alpha": alpha[0], "means2d": meta["means2d"],
            "radii": meta["radii"][0, :m], "index": s["index"], "rigid_index": s["rigid_index"],
            "rigid_radii": meta["radii"][0, m:]}


@torch.no_grad()
def render_static(layer: StaticLayer, viewmat: Tensor, K: Tensor, width: int, height: int,
                  backend: str = "auto", covars: Tensor | None = None) -> dict:
    """{"color" [H,W,3] (over black), "alpha" [H,W,1], "depth" [H,W] expected camera z
    (0 where alpha < 1e-3)}; no gradients. `covars`: layer.covars computed once by a caller
    that renders many views of the same layer (per view they were a third of 06's static
    renders: 62 ms a view at 120k Gaussians)."""
    dev = viewmat.device
    if len(layer) == 0:
        z = torch.zeros(height, width, 3, device=dev)
        return {"color": z, "alpha": z[..., :1], "depth": z[..., 0]}
    colors = shade(layer.sh, layer.means, camera_center(viewmat))
    out, alpha, _ = raster_sliced(layer.means, layer.covars if covars is None else covars, layer.opacities, colors,
                            viewmat, K, width, height, backend, mode="RGB+ED")
    depth = torch.where(alpha[0, ..., 0] > 1e-3, out[0, ..., 3], torch.zeros_like(alpha[0, ..., 0]))
    return {"color": out[0, ..., :3], "alpha": alpha[0], "depth": depth}


def render_joint(model: Gaussians4D, t: float, layer: StaticLayer, viewmat: Tensor, K: Tensor,
                 width: int, height: int, backend: str = "auto") -> dict:
    """Static + sliced dynamic Gaussians, depth-sorted together.

    {"color" [H,W,3] the full image (over black), "alpha" [H,W,1] its alpha,
    "dyn_share" [H,W,1] the part of the pixel painted by dynamic Gaussians, "means2d"
    [1,M,2] (grad retained; the dynamic ones are the first M), "radii" [M,2], "index" [M]}.
    """
    s = model.at_time(t)
    center = camera_center(viewmat)
    m = s["index"].numel()
    with torch.no_grad():
        st_cov = layer.covars
        st_col = shade(layer.sh, layer.means, center)
    dyn_col = shade(s["sh"], s["means"], center) if m else st_col[:0]
    one = lambda n, v: torch.full((n, 1), v, device=st_col.device)  # noqa: E731
    colors = torch.cat([torch.cat([dyn_col, one(m, 1.0)], 1),
                        torch.cat([st_col, one(len(layer), 0.0)], 1)])
    means = torch.cat([s["means"], layer.means])
    covars = torch.cat([s["covars"], st_cov])
    opac = torch.cat([s["opacities"], layer.opacities])
    img, alpha, meta = raster_sliced(means, covars, opac, colors, viewmat, K, width, height, backend)
    return {"color": img[0, ..., :3], "alpha": alpha[0], "dyn_share": img[0, ..., 3:4],
            "means2d": meta["means2d"], "radii": meta["radii"][0, :m], "index": s["index"]}


def premultiplied(color: Tensor, alpha: Tensor) -> tuple[Tensor, Tensor]:
    """(c, a) that an 8-bit RGBA layer can hold: a in [0, 1] and 0 <= c <= a per channel.
    Gaussian colours are only clamped below, so an over-bright splat can give c > a, a
    straight colour over 1 that no PNG stores; clamping it here keeps the written render
    equal to Eq. 7 of the written layers."""
    a = alpha.clamp(0, 1)
    return torch.minimum(color.clamp_min(0), a), a


def composite(c_dyn: Tensor, a_dyn: Tensor, i_static: Tensor) -> Tensor:
    """Eq. 7: I = C_dyn + (1 - A_dyn) I_static ([H,W,3], premultiplied C_dyn)."""
    return c_dyn + (1.0 - a_dyn) * i_static
