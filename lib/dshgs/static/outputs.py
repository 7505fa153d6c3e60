"""What stage 05 leaves behind: the model in world units (PLY), renders, metrics, curves."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from .. import io
from ..eval.metrics import psnr as psnr_np
from ..eval.metrics import ssim as ssim_np
from ..gaussians.model import GaussianModel
from ..train.cameras import Normalization


def world_model(model: GaussianModel, norm: Normalization) -> GaussianModel:
    """A copy of a model trained in the normalised frame, in world units: means undone,
    log-scales shifted by -log(scale); rotations, opacities and SH are unchanged (the
    normalisation is a translation and a uniform scale, so view directions do not change)."""
    p = {k: v.detach().cpu().clone() for k, v in model.params.items()}
    c = torch.as_tensor(norm.center, dtype=p["means"].dtype)
    p["means"] = p["means"] / norm.scale + c
    p["scales"] = p["scales"] - math.log(norm.scale)
    return GaussianModel(p, model.max_sh_degree)


def frame_metrics(render: np.ndarray, frame: np.ndarray, static: np.ndarray) -> dict:
    """PSNR (dB) and SSIM over static pixels (bool [H,W]) of float [H,W,3] images in [0,1];
    None where no pixel is static (see dshgs.eval.metrics)."""
    p = psnr_np(render, frame, static)
    s = ssim_np(render, frame, static) if min(frame.shape[:2]) >= 11 else None
    return {"psnr": None if p is None else (round(p, 4) if math.isfinite(p) else p),
            "ssim": None if s is None else round(s, 5),
            "static_fraction": round(float(static.mean()), 5)}


def summarize(per_frame: list[dict], key: str) -> float | None:
    vals = [f[key] for f in per_frame if f.get(key) is not None and math.isfinite(f[key])]
    return round(float(np.mean(vals)), 4) if vals else None


def plot_curves(path: Path, curves: dict) -> None:
    """curves.png: training loss and PSNR (static pixels) against step, held-out PSNR
    against step and against training wall time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6), dpi=100)
    step = np.asarray(curves["step"])
    loss = np.asarray(curves["loss"])
    psnr = np.asarray(curves["psnr"], np.float64)
    k = max(1, len(step) // 100)
    smooth = lambda a: np.convolve(a, np.ones(k) / k, mode="valid") if len(a) >= k else a  # noqa: E731
    ax[0].plot(step[: len(smooth(loss))] + k // 2, smooth(loss))
    ax[0].set(xlabel="step", ylabel="loss", title="training loss", yscale="log")
    ax[1].plot(step[: len(smooth(psnr))] + k // 2, smooth(psnr), label="training frame")
    if curves["eval_step"]:
        ax[1].plot(curves["eval_step"], curves["eval_psnr"], "o-", label="held-out")
        ax[2].plot(curves["eval_wall"], curves["eval_psnr"], "o-", color="C1")
    ax[1].set(xlabel="step", ylabel="PSNR (dB), static pixels", title="PSNR")
    ax[1].legend()
    ax[2].set(xlabel="training wall time (s)", ylabel="held-out PSNR (dB)", title="PSNR vs time")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    with io.atomic_write(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
