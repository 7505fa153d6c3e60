"""Stage 06 outputs: renders of every frame at full size, the model files and metrics.

    render/00000.png      composite I = C_dyn + (1 - A_dyn) I_static (RGB 8-bit)
    background/00000.png  I_static: the static layer (05's model plus the demoted Gaussians)
    foreground/00000.png  RGBA 8-bit: colour C_dyn / A_dyn (un-premultiplied; 0 where
                          A_dyn < 1/255), alpha A_dyn
    alpha/00000.png       A_dyn as 8-bit gray
    dynamic.npz           the 4D Gaussians and the rigid movers (fields in docs/formats.md)
    static_demoted.ply    3DGS PLY of the Gaussians demoted to 3D (possibly 0 vertices)
    checkpoint.pt         {"model": Gaussians4D.state_dict(), "demoted": arrays, "config",
                          "normalization", "n_frames", "rigid": RigidLayer.state_dict() or None}
    metrics.json, curves.json
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from .. import io
from ..eval.metrics import psnr as np_psnr
from ..eval.metrics import ssim as np_ssim
from ..gaussians4d.model import Gaussians4D
from ..gaussians4d.render import composite, premultiplied, render_dynamic
from ..gaussians4d.rigid import RigidLayer
from ..gaussians4d.slicing import CULL_THRESHOLD
from ..gaussians4d.static_layer import StaticLayer
from .training_views import DynamicScene

NPZ_FORMAT = 1


def _u8(img: torch.Tensor) -> np.ndarray:
    return (img.clamp(0, 1).cpu().numpy() * 255.0 + 0.5).astype(np.uint8)


@torch.no_grad()
def render_all(model: Gaussians4D, static_full: StaticLayer | None, scene: DynamicScene,
               backend: str, progress=None, device: str = "cpu"):
    """Yield (i, composite [H,W,3], i_static, c_dyn, a_dyn [H,W,1]) at full size, per frame
    (CPU tensors; rendered on `device`)."""
    from .train import static_renders  # circular at import time otherwise

    dev = torch.device(device)
    w, h = scene.full_width, scene.full_height
    K = scene.K_at(w, h).to(dev)
    model = model.to(dev)
    i_static, _ = static_renders(static_full.to(dev) if static_full is not None else None,
                                 scene, backend, w, h)
    frames = range(scene.n_frames)
    for i in (progress(frames, total=len(frames), desc="06 render") if progress else frames):
        yield (i, *composite_frame(model, scene, i, i_static, K, w, h, backend))


@torch.no_grad()
def composite_frame(model: Gaussians4D, scene: DynamicScene, i: int, i_static, K, w: int, h: int,
                    backend: str):
    """Frame i at w x h (K for that size, on the model's device): composite [H,W,3], I_static,
    premultiplied C_dyn [H,W,3] and A_dyn [H,W,1], CPU tensors; i_static from static_renders
    at the same size. The model's rigid movers (`model.rigid`) are drawn at frame i's pose."""
    from .train import static_frame  # circular at import time otherwise

    dev = K.device
    r = render_dynamic(model, float(scene.times[i]), scene.viewmats[i].to(dev), K, w, h, backend, frame=i)
    c, a = premultiplied(r["color"], r["alpha"])
    bg = static_frame(i_static, i, dev)
    return composite(c, a, bg).clamp(0, 1).cpu(), bg.cpu(), c.cpu(), a.cpu()


def foreground_rgba(c: torch.Tensor, a: torch.Tensor) -> np.ndarray:
    """uint8 [H,W,4]: the premultiplied colour c [H,W,3] un-premultiplied (0 where the alpha
    a [H,W,1] is under 1/255), and a."""
    fg = torch.where(a > 1.0 / 255, c / a.clamp_min(1e-6), torch.zeros_like(c))
    return np.concatenate([_u8(fg), _u8(a)], -1)


def write_frames(out: Path, model: Gaussians4D, static_full: StaticLayer | None,
                 scene: DynamicScene, frames: list[Path], backend: str, progress=None,
                 device: str = "cpu", train_ids: list[int] | None = None) -> dict:
    """Write render/, background/, foreground/, alpha/; return full-size metrics vs frames
    (all frames, and split into trained / held-out frames when `train_ids` is given)."""
    for sub in ("render", "background", "foreground", "alpha"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    per = {"psnr": [], "ssim": [], "psnr_dynamic": [], "psnr_static": []}
    for i, img, bg, c, a in render_all(model, static_full, scene, backend, progress, device):
        name = f"{i:05d}.png"
        io.write_image(out / "render" / name, _u8(img))
        io.write_image(out / "background" / name, _u8(bg))
        io.write_rgba(out / "foreground" / name, foreground_rgba(c, a))
        io.write_image(out / "alpha" / name, _u8(a[..., 0]))
        gt = io.read_image(frames[i]).astype(np.float64) / 255.0
        rend = _u8(img).astype(np.float64) / 255.0  # what was written, as `dshgs eval` reads it
        mask = _full_mask(scene, i, gt.shape[:2])
        per["psnr"].append(np_psnr(rend, gt))
        per["ssim"].append(np_ssim(rend, gt))
        per["psnr_dynamic"].append(np_psnr(rend, gt, mask) if mask.any() else None)
        per["psnr_static"].append(np_psnr(rend, gt, ~mask) if (~mask).any() else None)

    def mean(v, which=None):
        v = [min(x, 100.0) for k, x in enumerate(v)  # identical images: inf -> 100 dB
             if x is not None and (which is None or k in which)]
        return float(np.mean(v)) if v else None
    out = {"psnr": mean(per["psnr"]), "ssim": mean(per["ssim"]),
           "psnr_dynamic": mean(per["psnr_dynamic"]), "psnr_static": mean(per["psnr_static"])}
    trained = set(range(scene.n_frames)) if train_ids is None else set(train_ids)
    held = set(range(scene.n_frames)) - trained
    for name, which in (("train", trained), ("holdout", held)):
        out[name] = {"frames": len(which), "psnr": mean(per["psnr"], which),
                     "ssim": mean(per["ssim"], which),
                     "psnr_dynamic": mean(per["psnr_dynamic"], which),
                     "psnr_static": mean(per["psnr_static"], which)}
    out["per_frame"] = per
    return out


def _full_mask(scene: DynamicScene, i: int, hw: tuple[int, int]) -> np.ndarray:
    """The dynamic mask of frame i at full size (nearest-neighbour from the training size)."""
    import cv2

    m = scene.masks[i].numpy().astype(np.uint8)
    if m.shape != hw:
        m = cv2.resize(m, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)
    return m.astype(bool)


def npz_arrays(model: Gaussians4D, scene: DynamicScene, mode: str) -> dict:
    """dynamic.npz content: the model (see Gaussians4D.to_npz), its rigid movers' section
    (RigidLayer.to_npz; no rows without movers) plus how to read it."""
    d = model.to_npz()
    rigid = model.rigid if model.rigid is not None else RigidLayer.empty(scene.n_frames, model.sh_degree)
    d.update(rigid.to_npz())
    d.update({
        "format": np.int32(NPZ_FORMAT),
        "mode": np.array(mode),
        "n_frames": np.int32(scene.n_frames),
        "t0_frame": np.int32(0),
        "t1_frame": np.int32(max(scene.n_frames - 1, 0)),
        "cull_threshold": np.float32(CULL_THRESHOLD),
        "coords": np.array("normalized"),
        "norm_center": np.asarray(scene.norm.center, np.float64),
        "norm_scale": np.float64(scene.norm.scale),
    })
    return d


def empty_npz(n_frames: int, norm, sh_degree: int, time_degree: int, mode: str) -> dict:
    """A valid dynamic.npz with no Gaussians (nothing moves)."""
    from ..gaussians4d.sh4d import num_coefficients

    d = Gaussians4D.empty(sh_degree, time_degree).to_npz()
    d.update(RigidLayer.empty(n_frames, sh_degree).to_npz())
    assert d["sh"].shape[1:] == (num_coefficients(sh_degree, time_degree), 3)
    d.update({"format": np.int32(NPZ_FORMAT), "mode": np.array(mode),
              "n_frames": np.int32(n_frames), "t0_frame": np.int32(0),
              "t1_frame": np.int32(max(n_frames - 1, 0)),
              "cull_threshold": np.float32(CULL_THRESHOLD), "coords": np.array("normalized"),
              "norm_center": np.asarray(norm.center, np.float64),
              "norm_scale": np.float64(norm.scale)})
    return d


def finite_or_none(x):
    if x is None:
        return None
    return float(x) if math.isfinite(float(x)) else None
