"""Stage 06: hybrid 3D/4D Gaussians (paper §3.2-3.3): the static model of stage 05 frozen,
4D Gaussians (Yang et al. 2024) for what moves, composited by Eq. 7. Heavy imports stay
inside run(): the runner loads every stage module for each command."""
from __future__ import annotations

from dshgs.dynamic.config import DynamicConfig
from dshgs.params import check, defaults

VERSION = 1
INPUTS = ["source", "03_classify", "04_sfm", "05_static"]
OUTPUTS = ["checkpoint.pt", "dynamic.npz", "static_demoted.ply", "render/", "background/",
           "foreground/", "alpha/", "metrics.json", "curves.json"]
PARAMS = defaults(DynamicConfig)  # every param, its default and meaning: lib/dshgs/dynamic/config.py


def check_params(params: dict) -> None:
    """Ranges and choices (cheap: called for every command); DshgsError naming the param."""
    check(DynamicConfig, params, "06_dynamic")


def run(ctx) -> dict:
    from dshgs.dynamic.run import run_dynamic
    from dshgs.params import from_params
    from dshgs.artifacts import final_masks_dir

    return run_dynamic(ctx.frames, sfm_dir=ctx.inputs["04_sfm"], static_dir=ctx.inputs["05_static"],
                       mask_dir=final_masks_dir(ctx.inputs["04_sfm"], ctx.inputs["03_classify"]),
                       out=ctx.out, cfg=from_params(DynamicConfig, ctx.params), log=ctx.log,
                       progress=ctx.progress if ctx.show_progress else None,
                       checkpoint=ctx.checkpoint, device=ctx.device)
