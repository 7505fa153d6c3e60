"""Stage 03's params as the library reads them: defaults and checks derived from the typed
config (config.py). Imports nothing heavy (the stage module loads it when every CLI
command starts)."""
from __future__ import annotations

from ...errors import DshgsError
from ...params import check, defaults
from .config import ClassifyConfig

DEFAULTS: dict = defaults(ClassifyConfig)  # every param, its doc and range: config.py


def check_params(params: dict) -> None:
    """Ranges and choices of stage 03's params (config.py), and the one rule across two of
    them; DshgsError naming the param and the fix. Keys missing from `params` are not
    checked (defaults are valid)."""
    check(ClassifyConfig, params, "03_classify")
    p = params
    if "threshold_px" in p and "min_threshold_px" in p and \
            float(p["min_threshold_px"]) > float(p["threshold_px"]):
        raise DshgsError(f"03_classify params: min_threshold_px={p['min_threshold_px']} exceeds "
                         f"threshold_px={p['threshold_px']}; lower it or raise threshold_px")


def resolve_params(params: dict | None) -> dict:
    """Defaults overlaid with `params` (unknown keys are errors), checked."""
    p = dict(DEFAULTS)
    for k, v in (params or {}).items():
        if k not in DEFAULTS:
            raise DshgsError(f"03_classify: unknown param {k!r}; known: {sorted(DEFAULTS)}")
        p[k] = v
    check_params(p)
    return p
