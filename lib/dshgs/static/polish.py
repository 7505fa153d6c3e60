"""A last pass over the frames training never saw, after they have been measured.

Why: the held-out frames measure novel-view quality, so training must not see them. But
stage 05's product is also the delivered render of every input frame (static layer,
background video, 06's frozen background), and one frame in `holdout_every` of it came
from a model that never saw that view. On DAVIS bmx-trees the worst rendered frame of the
clip was a held-out one (frame 52: static pixels 23.4 dB, its trained neighbours 24.4-28.6).
So once the held-out metrics are written, the model takes `polish_steps` steps per untrained
frame, each one alternating with a trained frame (so that what was learnt elsewhere is
held in place), at the cameras 05 fitted to them; nothing is densified or pruned and the
cameras stay where they are. metrics.json keeps the held-out numbers from before this pass
(`holdout`) beside the ones after (`polish.holdout_after`), which measure fit, not
generalisation.

The trained frames the model fits worst get the same pass (`polish_worst`, the lowest
static PSNR at the training size after training; `worst_trained`). On a moving camera they are the clip's ends: content
there is seen by few frames, so it had few of the training steps (DAVIS car-roundabout:
static pixels of frames 0 and 74 at 25.0 and 25.3 dB, the middle of the clip 28-31).

    report = polish(model, data, untrained, cfg, log=log, progress=progress,
                    worst=worst_trained(model, data, cfg))
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
import torch

from ..gaussians.model import GaussianModel
from ..train.losses import photometric_loss
from .config import StaticConfig
from .train import TrainData, _mix, background_color, eval_background, frame_psnr


def polish_schedule(untrained: list[int], trained: list[int], steps_each: int, seed: int) -> list[int]:
    """Positions to train on, in order: every untrained position `steps_each` times (a seeded
    permutation per round), each followed by a trained position drawn at random."""
    if not untrained or steps_each <= 0:
        return []
    g = torch.Generator().manual_seed(_mix(seed, 0, 0x9071))
    order = []
    for _ in range(steps_each):
        for k in torch.randperm(len(untrained), generator=g).tolist():
            order.append(untrained[k])
            if trained:
                order.append(trained[int(torch.randint(len(trained), (1,), generator=g))])
    return order


@torch.no_grad()
def worst_trained(model: GaussianModel, data: TrainData, cfg: StaticConfig) -> list[tuple[int, float]]:
    """(position, static PSNR) of the ceil(polish_worst x trained) trained frames the model
    fits worst, worst first: each rendered at the training size against its static pixels."""
    n = int(np.ceil(cfg.polish_worst * len(data.train))) if cfg.polish_steps > 0 else 0
    if n <= 0:
        return []
    bg = eval_background(cfg.background)
    scores = [(k, p) for k in data.train
              if (p := frame_psnr(model, data, k, cfg.sh_degree, bg)) is not None]
    scores.sort(key=lambda kv: kv[1])
    return scores[:n]


def polish(model: GaussianModel, data: TrainData, untrained: list[int], cfg: StaticConfig,
           log=None, progress: Callable | None = None, worst: list[tuple[int, float]] | None = None) -> dict:
    """Train `model` in place on `untrained` (positions into data.cams) and the `worst`
    trained positions (worst_trained) with trained frames interleaved (polish_schedule);
    data.cams holds the cameras the outputs use. Returns the report for metrics.json
    (steps, seconds, frames)."""
    worst = worst or []
    order = polish_schedule(untrained + [k for k, _ in worst], data.train, cfg.polish_steps, cfg.seed)
    report = {"steps_per_frame": cfg.polish_steps, "frames": len(untrained), "steps": len(order),
              "worst_trained": [{"frame": data.cams.frame_ids[k], "psnr_before": round(v, 3)} for k, v in worst]}
    if not order:
        return report
    dev = model.means.device
    opts = model.make_optimizers(cfg.extent)
    # the rate training ended at: the means only settle, they do not travel
    GaussianModel.set_means_lr(opts, GaussianModel.means_lr(1, 1, cfg.extent))
    viewmats, Ks = data.cams.viewmats.to(dev), data.cams.Ks.to(dev)
    W, H = data.cams.width, data.cams.height
    t0 = time.perf_counter()
    losses = []
    it = enumerate(order)
    bar = progress(it, total=len(order), desc="05_static polish") if progress else it
    for step, k in bar:
        bg = background_color(cfg.background, 1_000_000 + step, cfg.seed).to(dev)
        render, _, _ = model.render(viewmats[k:k + 1], Ks[k:k + 1], W, H, sh_degree=cfg.sh_degree,
                                    backgrounds=bg[None])
        loss, _ = photometric_loss(render[0], data.image(k, dev), data.weight(k, dev), cfg.ssim_lambda)
        loss.backward()
        for opt in opts.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        losses.append(float(loss.detach()))
    report["seconds"] = round(time.perf_counter() - t0, 2)
    per_round = len(order) // cfg.polish_steps
    report["loss_first_round"] = round(float(np.mean(losses[:per_round])), 5)
    report["loss_last_round"] = round(float(np.mean(losses[-per_round:])), 5)
    if log:
        log.info(f"05_static: polish: {len(order)} steps ({cfg.polish_steps} per frame x {len(untrained)} "
                 f"not trained on and {len(worst)} trained ones fitted worst"
                 + (f" ({worst[0][1]:.2f}-{worst[-1][1]:.2f} dB)" if worst else "")
                 + f", each with a trained one) in {report['seconds']:.1f} s, loss "
                 f"{report['loss_first_round']:.4f} -> {report['loss_last_round']:.4f}")
    return report
