"""Stage 03: which instances move (paper §3.1, Eq. 1): epipolar-consistent match density per
instance mask, decided once per instance, written as a dynamic mask per frame."""
from __future__ import annotations

from dshgs.motion.twoview.params import DEFAULTS
from dshgs.motion.twoview.params import check_params as _check

VERSION = 3
INPUTS = ["source", "01_sam2", "02_roma"]
OUTPUTS = ["masks/", "scores.json", "pairs.json", "densities.png"]
PARAMS = dict(DEFAULTS)  # every param, its default and meaning: lib/dshgs/motion/twoview/config.py


def check_params(params: dict) -> None:
    """Ranges and choices (tau_density, tau_ratio in (0, 1), ...): DshgsError naming the param."""
    _check(params)


def run(ctx) -> dict:
    from dshgs.motion.twoview.run import classify_stage  # heavy imports here: every CLI command loads this module

    return classify_stage(ctx.frames, ctx.camera, ctx.inputs["01_sam2"], ctx.inputs["02_roma"], ctx.out,
                          ctx.params, ctx.log,
                          progress=lambda it, total=None, desc=None: ctx.progress(it, total, desc))
