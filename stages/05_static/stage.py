"""Stage 05: static 3D Gaussian splatting on the static pixels of every frame (paper §3.3).

Initialised from the 04_sfm points, trained in 04's normalised frame, supervised by a
masked L1 + D-SSIM that ignores the final dynamic pixels (04's verified masks), so they
feed neither the loss nor densification. The cameras are refined with the Gaussians
(pose_opt) and written to cameras.json, which 06 and the export read.

The one contract (dshgs.stage): `dshgs.static.run.run(inputs, out, cfg, ctx)` with cfg a
`StaticConfig` (lib/dshgs/static/config.py: every param, its default, meaning, range and rules).
Heavy imports stay inside run(): the runner loads every stage module for each command."""
from __future__ import annotations

from dshgs.static.config import StaticConfig
from dshgs.params import check, defaults

VERSION = 1
INPUTS = ["source", "03_classify", "04_sfm"]
OUTPUTS = ["checkpoint.pt", "static.ply", "render/", "alpha/", "metrics.json",
           "curves.json", "curves.png", "cameras.json"]
CONFIG = StaticConfig
PARAMS = defaults(CONFIG)


def check_params(params: dict) -> None:
    """Ranges, choices and the rules across params (cheap: called for every command)."""
    check(CONFIG, params, "05_static")


def run(ctx) -> dict:
    from dshgs.static.run import run

    return ctx.call(run, CONFIG)
