"""Stage 06: hybrid 3D/4D Gaussians (paper §3.2-3.3): the static model of stage 05 frozen,
4D Gaussians (Yang et al. 2024) for what moves, composited by Eq. 7.

The one contract (dshgs.stage): `dshgs.dynamic.run.run(inputs, out, cfg, ctx)` with cfg a
`DynamicConfig` (lib/dshgs/dynamic/config.py: every param, its default, meaning, range and rules).
Heavy imports stay inside run(): the runner loads every stage module for each command."""
from __future__ import annotations

from dshgs.dynamic.config import DynamicConfig
from dshgs.params import check, defaults

VERSION = 1
INPUTS = ["source", "01_sam2", "03_classify", "04_sfm", "05_static"]
OUTPUTS = ["checkpoint.pt", "dynamic.npz", "static_demoted.ply", "render/", "background/",
           "foreground/", "alpha/", "metrics.json", "curves.json"]
CONFIG = DynamicConfig
PARAMS = defaults(CONFIG)


def check_params(params: dict) -> None:
    """Ranges, choices and the rules across params (cheap: called for every command)."""
    check(CONFIG, params, "06_dynamic")


def run(ctx) -> dict:
    from dshgs.dynamic.run import run

    return ctx.call(run, CONFIG)
