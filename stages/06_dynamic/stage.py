"""Stage 06: hybrid 3D/4D Gaussians (paper §3.2-3.3): the static model of stage 05 frozen,
4D Gaussians (Yang et al. 2024) for what moves, composited by Eq. 7. Heavy imports stay
inside run(): the runner loads every stage module for each command."""
from __future__ import annotations

VERSION = 1
INPUTS = ["source", "03_classify", "04_sfm", "05_static"]
OUTPUTS = ["checkpoint.pt", "dynamic.npz", "static_demoted.ply", "render/", "background/",
           "foreground/", "alpha/", "metrics.json", "curves.json"]
# Every param and its default; the meaning of each is in README.md (and DynamicConfig).
PARAMS = {
    "mode": "hybrid",            # hybrid | all4d (plain 4DGS baseline)
    "composite": "alpha",        # alpha (Eq. 7) | joint (one depth-sorted rasterization)
    "iterations": 1200,
    "ssim_lambda": 0.2,
    "bg_weight": 0.05,
    "bg_alpha_max": 0.99,
    "retrain_iters": 0,
    "retrain_bg_scale": 4.0,
    "sh_degree": 1,
    "time_degree": 1,
    "max_side": 0,
    "init_points_per_frame": 300,
    "init_pixels_per_point": 4.0,
    "init_opacity": 0.5,
    "init_time_std_frames": 1.0,
    "init_velocity": True,
    "all4d_time_std": 0.45,
    "lr_means": 1.6e-4,
    "lr_means_final": 1.6e-6,
    "lr_time": 1.6e-3,
    "lr_scales": 5e-3,
    "lr_quats": 1e-3,
    "lr_opacity": 5e-2,
    "lr_sh": 2.5e-3,
    "refine_start": 100,
    "refine_stop": 900,
    "refine_every": 100,
    "grad2d": 2e-4,
    "grow_scale3d": 0.01,
    "prune_opacity": 0.005,
    "prune_scale3d": 0.1,
    "max_gaussians": 20000,
    "gaussians_per_dynamic_pixel": 0.5,
    "demote": True,
    "demote_at": 0.75,
    "demote_time_scale": 1.0,
    "demote_motion": 0.5,
    "min_dynamic_pixels": 1,
    "log_every": 10,
    "holdout_every": 0,
    "seed": 0,
    "backend": "auto",
    "threads": 1,
    "checkpoint_every": 300,   # steps between resumable checkpoints (the runner reads it)
}


def run(ctx) -> dict:
    from dshgs.train.dynamic_stage import run_dynamic

    return run_dynamic(ctx.frames, ctx.inputs, ctx.out, ctx.params, ctx.log,
                       progress=ctx.progress if ctx.show_progress else None,
                       checkpoint=ctx.checkpoint, device=ctx.device)
