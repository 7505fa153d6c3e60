"""Stage 05: static 3D Gaussian splatting on the static pixels of every frame (paper §3.3).

Initialised from the 04_sfm points, trained in 04's normalised frame, supervised by a
masked L1 + D-SSIM that ignores the final dynamic pixels (04's verified masks), so they
feed neither the loss nor densification. The cameras are refined with the Gaussians
(pose_opt) and written to cameras.json, which 06 and the export read. Heavy imports stay inside run(): the runner
loads every stage module for each command.
"""
from __future__ import annotations

from dshgs.params import check, defaults
from dshgs.static.config import StaticConfig

VERSION = 1
INPUTS = ["source", "03_classify", "04_sfm"]
OUTPUTS = ["checkpoint.pt", "static.ply", "render/", "alpha/", "metrics.json",
           "curves.json", "curves.png", "cameras.json"]
PARAMS = defaults(StaticConfig)  # every param, its default and meaning: lib/dshgs/static/config.py


def check_params(params: dict) -> None:
    """Ranges and choices (cheap: called for every command); DshgsError naming the param."""
    check(StaticConfig, params, "05_static")


def run(ctx) -> dict:
    from dshgs.params import from_params
    from dshgs.static.run import run_static
    from dshgs.artifacts import final_masks_dir

    return run_static(ctx.frames, ctx.inputs["04_sfm"],
                      final_masks_dir(ctx.inputs["04_sfm"], ctx.inputs["03_classify"]),
                      ctx.out, from_params(StaticConfig, ctx.params), checkpoint=ctx.checkpoint,
                      progress=lambda it, total=None, desc=None: ctx.progress(it, total, desc),
                      log=ctx.log, device=ctx.device)
