"""Stage 04: cameras and sparse points of the static scene (paper §3.3 "Initialization":
masked images -> COLMAP), with the dynamic masks of stage 03 keeping SIFT off moving objects;
then every region verified against the reconstructed static scene over many frames
(dshgs.motion.multiview), and the final dynamic masks written here (`masks/`: what 05, 06 and
the export read).

The one contract (dshgs.stage): `dshgs.sfm.run.run(inputs, out, cfg, ctx)` with cfg a
`SfmConfig` (lib/dshgs/sfm/config.py: every param, its default, meaning, range and rules).
Heavy imports stay inside run(): the runner loads every stage module for each command."""
from __future__ import annotations

from dshgs.sfm.config import SfmConfig
from dshgs.params import check, defaults

VERSION = 3
INPUTS = ["source", "01_sam2", "02_roma", "03_classify"]
OUTPUTS = ["sparse/", "cameras.json", "normalization.json", "registration.json", "trajectory.png",
           "masks/", "verify.json", "rigid.json"]
CONFIG = SfmConfig
PARAMS = defaults(CONFIG)


def check_params(params: dict) -> None:
    """Ranges, choices and the rules across params (cheap: called for every command)."""
    check(CONFIG, params, "04_sfm")


def run(ctx) -> dict:
    from dshgs.sfm.run import run

    return ctx.call(run, CONFIG)
