"""Stage 04: cameras and sparse points of the static scene (paper §3.3 "Initialization":
masked images -> COLMAP), with the dynamic masks of stage 03 keeping SIFT off moving objects;
then every region verified against the reconstructed static scene over many frames, and the
final dynamic masks written here (`masks/`: what 05, 06 and the export read)."""
from __future__ import annotations

from dshgs.sfm.config import check_stage_params, stage_defaults

VERSION = 3
INPUTS = ["source", "01_sam2", "02_roma", "03_classify"]
OUTPUTS = ["sparse/", "cameras.json", "normalization.json", "registration.json", "trajectory.png",
           "masks/", "verify.json"]
PARAMS = stage_defaults()  # every param, its default and meaning: lib/dshgs/sfm/config.py


def check_params(params: dict) -> None:
    """Ranges and choices (cheap, no pycolmap: called for every command); DshgsError naming the param."""
    check_stage_params(params)


def run(ctx) -> dict:
    from dshgs.sfm.run import sfm_stage  # heavy imports here: every CLI command loads this module

    # Without 03_classify (tests, or a pipeline that skips it) nothing counts as dynamic.
    return sfm_stage(ctx.frames, ctx.camera, ctx.out, ctx.params, ctx.log,
                     classify_dir=ctx.inputs.get("03_classify"), instances_dir=ctx.inputs.get("01_sam2"),
                     pairs_dir=ctx.inputs.get("02_roma"))
