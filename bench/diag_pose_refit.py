"""Are 05's cameras converged? Refit some of them to the frozen static model and report the gain.

    .venv/bin/python bench/diag_pose_refit.py --artifacts /tmp/e2e_store --dataset davis-blackswan --frames 1,20,49

For each frame: static-pixel PSNR from 05's refined camera (cameras.json), then from that camera
after `fit_pose` (40 Adam steps at lr 1e-3, the held-out cameras' fit), and how far it moved.
A converged camera gains nothing; a gain of dB on training frames means the cameras ended
training off the model (issue 20: dense Adam on the pose deltas left 0.5-1.3 px on DAVIS
blackswan). Uses the newest 05 artifact of the dataset (and the newest 04 for the masks).
"""
from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import numpy as np
import torch

from dshgs.gaussians.model import GaussianModel
from dshgs.static.train import eval_background
from dshgs.train.cameras import Normalization, load_cameras
from dshgs.train.inputs import as_float_image, load_frames, static_weights
from dshgs.train.pose_opt import fit_pose, refined_renderer


def newest(folder: Path, marker: str) -> Path:
    found = sorted((p.parent for p in folder.glob(f"*/{marker}")), key=lambda p: os.path.getmtime(p / marker))
    if not found:
        raise SystemExit(f"no artifact with {marker} under {folder}")
    return found[-1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--artifacts", type=Path, default=Path("artifacts"))
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--frames", required=True, help="comma-separated frame indices")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--lr", type=float, default=1e-3)
    a = ap.parse_args()
    store = a.artifacts / a.dataset
    d05, d04 = newest(store / "05_static", "checkpoint.pt"), newest(store / "04_sfm", "masks")
    src = newest(store / "00_source", "frames") / "frames"
    ck = torch.load(d05 / "checkpoint.pt", weights_only=False)
    model = GaussianModel.from_state(ck["model"])
    norm = Normalization(np.asarray(ck["normalization"]["center"], np.float64), float(ck["normalization"]["scale"]))
    frames = sorted(p for p in src.iterdir() if p.suffix in (".png", ".jpg"))
    posed = load_cameras(d05 / "cameras.json", norm, len(frames), interpolated=True)
    W, H = posed.full_width, posed.full_height
    cams = posed.at_size(W, H)
    sel = [int(v) for v in a.frames.split(",")]
    imgs = load_frames(frames, sel, W, H)
    wts, _ = static_weights(d04 / "masks", sel, (W, H), W, H, int(ck["config"].get("mask_dilate_px", 4)))
    bg = eval_background(ck["config"].get("background", "random"))
    where = {i: k for k, i in enumerate(posed.frame_ids)}
    print(f"05 {d05.name}, 04 {d04.name}")
    for j, i in enumerate(sel):
        K = cams.Ks[where[i]:where[i] + 1]

        def render(V, K=K):
            return model.render(V[None], K, W, H, sh_degree=ck["config"]["sh_degree"], backgrounds=bg[None])[0][0]

        gt, w = as_float_image(imgs[j]), wts[j].float()

        def psnr(V):
            with torch.no_grad():
                e = (((render(V) - gt) ** 2).mean(-1) * w).sum() / w.sum()
            return 10 * math.log10(1 / max(float(e), 1e-12))

        V0 = posed.viewmats[where[i]]
        V, _, _ = fit_pose(refined_renderer(model, V0, K, W, H, ck["config"]["sh_degree"], bg[None]), V0, gt, w,
                           a.steps, a.lr)
        D = V.double() @ torch.linalg.inv(V0.double())
        deg = float(torch.rad2deg(torch.arccos(((torch.trace(D[:3, :3]) - 1) / 2).clamp(-1, 1))))
        print(f"frame {i}: static PSNR {psnr(V0):.2f} -> {psnr(V):.2f} dB; moved {deg:.4f} deg "
              f"(~{math.radians(deg) * float(K[0, 0, 0]):.2f} px), {float(D[:3, 3].norm()):.5f} scene units")


if __name__ == "__main__":
    main()
