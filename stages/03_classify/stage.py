"""Stage 03: which instances move (paper §3.1, Eq. 1): the share (criterion=ratio, the
default) or the relative density (criterion=density, the paper's Eq. 1) of each instance's
epipolar-consistent matches, decided once per instance, written as a dynamic mask per frame.

The one contract (dshgs.stage): `dshgs.motion.twoview.run.run(inputs, out, cfg, ctx)` with cfg a
`ClassifyConfig` (lib/dshgs/motion/twoview/config.py: every param, its default, meaning, range and rules).
Heavy imports stay inside run(): the runner loads every stage module for each command."""
from __future__ import annotations

from dshgs.motion.twoview.config import ClassifyConfig
from dshgs.params import check, defaults

VERSION = 3
INPUTS = ["source", "01_sam2", "02_roma"]
OUTPUTS = ["masks/", "scores.json", "pairs.json", "densities.png"]
CONFIG = ClassifyConfig
PARAMS = defaults(CONFIG)


def check_params(params: dict) -> None:
    """Ranges, choices and the rules across params (cheap: called for every command)."""
    check(CONFIG, params, "03_classify")


def run(ctx) -> dict:
    from dshgs.motion.twoview.run import run

    return ctx.call(run, CONFIG)
