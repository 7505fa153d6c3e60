"""Stage 05: static 3D Gaussian splatting on the static pixels of every frame (paper §3.3).

Initialised from the 04_sfm points, trained in 04's normalised frame, supervised by a
masked L1 + D-SSIM that ignores 03_classify's dynamic pixels (so they feed neither the
loss nor densification). Heavy imports stay inside run(): the runner loads every stage
module for each command.
"""
from __future__ import annotations

VERSION = 1
INPUTS = ["source", "03_classify", "04_sfm"]
OUTPUTS = ["checkpoint.pt", "static.ply", "renders/", "alphas/", "metrics.json",
           "curves.json", "curves.png"]
# cpu profile defaults (small and fast); the paper profile in pipeline.yaml raises
# iterations to 10000 (30000 for street scenes). Meanings: stages/05_static/README.md.
PARAMS = {
    "iterations": 1500,
    "ssim_lambda": 0.2,
    "sh_degree": 1,
    "sh_increase_every": 250,
    "extent": 1.0,
    "init_opacity": 0.1,
    "random_init": 0,
    "densify_start": 100,
    "densify_stop": 1000,
    "densify_every": 100,
    "densify_grad": 0.0002,
    "opacity_reset_every": 0,
    "prune_opacity": 0.005,
    "max_gaussians": 60000,
    "background": "random",
    "seed": 0,
    "eval_every": 100,
    "steps_per_frame": 0.0,
    "min_iterations": 500,
    "early_stop_patience": 0,
    "early_stop_delta": 0.05,
    "holdout_every": 8,
    "mask_dilate_px": 2,
    "render_scale": 1.0,
    "checkpoint_every": 500,
}


def check_params(params: dict) -> None:
    """Ranges the types cannot say (cheap: called for every command)."""
    from dshgs.errors import DshgsError

    def bad(key, want):
        raise DshgsError(f"05_static.{key}={params[key]!r}: {want}")

    if params["iterations"] < 1:
        bad("iterations", "use at least 1")
    if params["background"] not in ("random", "black", "white"):
        bad("background", "use random, black or white")
    if not 0 <= params["sh_degree"] <= 3:
        bad("sh_degree", "use 0..3")
    if not 0 < params["render_scale"] <= 1:
        bad("render_scale", "use a value in (0, 1]")
    if not 0 <= params["ssim_lambda"] <= 1:
        bad("ssim_lambda", "use a value in [0, 1]")
    for key in ("holdout_every", "mask_dilate_px", "checkpoint_every", "eval_every", "random_init",
                "steps_per_frame", "early_stop_patience"):
        if params[key] < 0:
            bad(key, "use 0 or more")
    if params["min_iterations"] < 1:
        bad("min_iterations", "use at least 1")
    if params["max_gaussians"] < 1 or params["densify_every"] < 1:
        bad("max_gaussians" if params["max_gaussians"] < 1 else "densify_every", "use at least 1")


def run(ctx) -> dict:
    from dshgs.train.run import run_static

    # the final masks: 04_sfm's (03's verified against the poses); 03's for an older 04
    masks = ctx.inputs["04_sfm"] / "masks"
    if not masks.is_dir():
        masks = ctx.inputs["03_classify"] / "masks"
    return run_static(ctx.frames, ctx.inputs["04_sfm"], masks if masks.is_dir() else None,
                      ctx.out, ctx.params, checkpoint=ctx.checkpoint,
                      progress=lambda it, total=None, desc=None: ctx.progress(it, total, desc),
                      log=ctx.log, device=ctx.device)
