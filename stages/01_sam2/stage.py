"""Stage 01: temporally consistent instance masks (paper §3.1 "Mask initialization").
Params: lib/dshgs/masks/config.py; library entry: dshgs.masks.run.segment_sequence."""
from __future__ import annotations

from dshgs.masks.config import MasksConfig
from dshgs.params import check, defaults

VERSION = 1
INPUTS = ["source"]
OUTPUTS = ["masks/", "instances.json", "contact_sheet.png"]
PARAMS = defaults(MasksConfig)


def check_params(params: dict) -> None:
    check(MasksConfig, params, "01_sam2")


def run(ctx) -> dict:
    from dshgs.masks.run import segment_sequence  # heavy imports here: every CLI command loads this module

    return segment_sequence(ctx.frames, ctx.params, ctx.out, log=ctx.log,
                            progress=lambda it, total=None, desc=None: ctx.progress(it, total, desc))
