"""Stage 01: temporally consistent instance masks (paper §3.1 "Mask initialization").

The one contract (dshgs.stage): `dshgs.masks.run.run(inputs, out, cfg, ctx)` with cfg a
`MasksConfig` (lib/dshgs/masks/config.py: every param, its default, meaning, range and rules).
Heavy imports stay inside run(): the runner loads every stage module for each command."""
from __future__ import annotations

from dshgs.masks.config import MasksConfig
from dshgs.params import check, defaults

VERSION = 1
INPUTS = ["source"]
OUTPUTS = ["masks/", "instances.json", "contact_sheet.png"]
CONFIG = MasksConfig
PARAMS = defaults(CONFIG)


def check_params(params: dict) -> None:
    """Ranges, choices and the rules across params (cheap: called for every command)."""
    check(CONFIG, params, "01_sam2")


def key_params(params: dict) -> dict:
    """What `backend: auto` resolves to now (which models are installed): part of the cache
    key, so installing the ISNet model re-runs 01 rather than reusing the classical masks."""
    from dshgs.masks.select import pick_backend

    return {"backend": pick_backend(params)[0]}


def run(ctx) -> dict:
    from dshgs.masks.run import run

    return ctx.call(run, CONFIG)
