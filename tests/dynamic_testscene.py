"""Stage 06 inputs built from a `dshgs synth` scene, without stages 01-05.

`make_inputs(root, scene, frames, size)` writes
    root/scene/       the synth scene (ground truth: frames, masks, background, depth, cameras)
    root/source/      frames + camera.json (synth.oracle.source_from_scene)
    root/03_classify/ masks/ = the ground-truth dynamic masks
    root/04_sfm/      GT cameras.json, normalization.json, sparse/ from GT depth (static pixels)
    root/05_static/   static.ply: a static model made from ground truth (see `static_from_scene`)
and returns a dict of those paths.

The static model is not trained by stage 05 (so stage 06's tests do not depend on it): every
`pixel_stride`-th static pixel of every frame (outside the GT masks) becomes one small
isotropic Gaussian at its GT depth with the GT background colour, then `finetune_iters`
steps of masked L1 on static pixels refine colours, opacities and scales (in 04's
normalised frame); static.ply is written in world units, as stage 05 writes it.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from dshgs import io
from dshgs.raster.sh import rgb_to_sh
from dshgs.gaussians4d.static_layer import StaticLayer
from dshgs.train.cameras import read_normalization
from dshgs.synth.oracle import backproject, masks_from_scene, sfm_from_scene, source_from_scene


def static_from_scene(scene: Path, sfm: Path, out: Path, pixel_stride: int = 3, pixel_scale: float = 0.6,
                      finetune_iters: int = 0, seed: int = 0) -> Path:
    """out/static.ply from the GT depth and background of `scene`, in 04's normalised frame."""
    from dshgs.raster import rasterize

    scene, out = Path(scene), Path(out)
    cams = io.read_json(scene / "cameras.json")
    norm = read_normalization(Path(sfm) / "normalization.json")
    K = np.asarray(cams["K"], np.float64)
    W, H = int(cams["width"]), int(cams["height"])
    rng = np.random.default_rng(seed)
    xyz, rgb, spacing = [], [], []
    for i, f in enumerate(cams["frames"]):
        depth = np.load(scene / "depth" / f"{i:05d}.npy")
        dyn = io.read_mask(scene / "masks" / f"{i:05d}.png")
        bg = io.read_image(scene / "background" / f"{i:05d}.png").astype(np.float32) / 255
        ok = ~dyn & np.isfinite(depth) & (depth > 0)
        oy, ox = rng.integers(0, pixel_stride, 2)
        grid = np.zeros_like(ok)
        grid[oy::pixel_stride, ox::pixel_stride] = True
        rows, cols = np.nonzero(ok & grid)
        pix = np.stack([cols, rows], 1)
        xyz.append(backproject(depth, K, f["world_to_camera"], pix))
        rgb.append(bg[rows, cols])
        spacing.append(depth[rows, cols] / K[0, 0] * pixel_scale)
    xyz = norm.apply(np.concatenate(xyz)).astype(np.float32)
    rgb = np.concatenate(rgb)
    s = (np.concatenate(spacing) * norm.scale).astype(np.float32)
    n = len(xyz)
    means = torch.from_numpy(xyz)
    log_scales = torch.from_numpy(np.log(s))[:, None].repeat(1, 3)
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1
    logits = torch.full((n,), math.log(0.8 / 0.2))
    sh = rgb_to_sh(torch.from_numpy(rgb))[:, None, :]
    if finetune_iters > 0:
        _finetune(scene, norm, cams, means, log_scales, quats, logits, sh, finetune_iters, seed,
                  rasterize)
    out.mkdir(parents=True, exist_ok=True)
    # world units, as stage 05 writes its static.ply
    StaticLayer(means, log_scales, quats, logits, sh).write_ply(out / "static.ply", norm)
    return out


def _finetune(scene, norm, cams, means, log_scales, quats, logits, sh, iters, seed, rasterize):
    """A few steps of masked L1 on colours, opacities and scales (in place)."""
    frames = [io.read_image(scene / f["file"]).astype(np.float32) / 255 for f in cams["frames"]]
    masks = [~io.read_mask(scene / "masks" / f"{i:05d}.png") for i in range(len(frames))]
    V = torch.tensor(np.stack([norm.world_to_camera(f["world_to_camera"]) for f in cams["frames"]]),
                     dtype=torch.float32)
    K = torch.tensor(cams["K"], dtype=torch.float32)
    params = [p.requires_grad_(True) for p in (sh, logits, log_scales)]
    opt = torch.optim.Adam([{"params": [sh], "lr": 2e-2}, {"params": [logits], "lr": 5e-2},
                            {"params": [log_scales], "lr": 5e-3}])
    g = torch.Generator().manual_seed(seed)
    W, H = int(cams["width"]), int(cams["height"])
    for _ in range(iters):
        i = int(torch.randint(len(frames), (1,), generator=g))
        img, _, _ = rasterize(means, quats, torch.exp(log_scales), torch.sigmoid(logits), sh,
                              V[i:i + 1], K[None], W, H, sh_degree=0)
        m = torch.from_numpy(masks[i].astype(np.float32))[..., None]
        loss = ((img[0] - torch.from_numpy(frames[i])).abs() * m).sum() / (3 * m.sum())
        opt.zero_grad()
        loss.backward()
        opt.step()
    for p in params:
        p.requires_grad_(False)


def make_inputs(root: Path, scene: str = "courtyard", frames: int = 12,
                size: tuple[int, int] = (128, 72), seed: int = 0, pixel_stride: int = 3, pixel_scale: float = 0.6,
                finetune_iters: int = 0) -> dict[str, Path]:
    from dshgs.synth import generate

    root = Path(root)
    sc = generate(scene, root / "scene", frames=frames, size=size, seed=seed, progress=False)
    src = source_from_scene(sc, root / "source")
    cls = masks_from_scene(sc, root / "03_classify")
    sfm = sfm_from_scene(sc, root / "04_sfm", n_points=3000, seed=seed)
    st = static_from_scene(sc, sfm, root / "05_static", pixel_stride=pixel_stride, pixel_scale=pixel_scale,
                           finetune_iters=finetune_iters, seed=seed)
    return {"scene": sc, "source": src, "03_classify": cls, "04_sfm": sfm, "05_static": st}
