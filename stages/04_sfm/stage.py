"""Stage 04: cameras and sparse points of the static scene (paper §3.3 "Initialization":
masked images -> COLMAP), with the dynamic masks of stage 03 keeping SIFT off moving objects."""
from __future__ import annotations

import tempfile
from pathlib import Path

from dshgs.sfm import DEFAULTS, reconstruct, write_outputs

VERSION = 1
INPUTS = ["source", "03_classify"]
OUTPUTS = ["sparse/", "cameras.json", "normalization.json", "registration.json", "trajectory.png"]
PARAMS = dict(DEFAULTS)  # every param and its default: see lib/dshgs/sfm/pipeline.py


def run(ctx) -> dict:
    # Without 03_classify (tests, or a pipeline that skips it) nothing counts as dynamic.
    classify = ctx.inputs.get("03_classify")
    dynamic_dir = Path(classify) / "masks" if classify is not None else None
    with tempfile.TemporaryDirectory(prefix="dshgs-sfm-") as work:
        result = reconstruct(ctx.frames, ctx.camera, ctx.params, Path(work), dynamic_dir, ctx.log)
        return write_outputs(result, ctx.out)
