"""Stage 02: matches between frames t and t + Δt (paper §3.1, "Matching-based classifier").

For every pair (t, t + delta), t = 0, stride, 2 stride, ...: matches with a certainty,
sampled by certainty as RoMa does; dense backends also keep a low-resolution warp.
Params: lib/dshgs/match/config.py. Formats: stages/02_roma/README.md, lib/dshgs/match/pairs.py.
"""
from __future__ import annotations

from dshgs.match.config import MatchConfig
from dshgs.params import check, defaults

VERSION = 3
INPUTS = ["source"]
OUTPUTS = ["pairs/", "pairs.json", "matches.png"]
PARAMS = defaults(MatchConfig)


def check_params(params: dict) -> None:
    check(MatchConfig, params, "02_roma")


def run(ctx) -> dict:
    import numpy as np  # heavy imports here: every CLI command loads this module

    from dshgs.match.run import match_sequence
    from dshgs.params import from_params

    K = ctx.camera.get("K")
    return match_sequence(ctx.frames, None if K is None else np.asarray(K, np.float64),
                          from_params(MatchConfig, ctx.params), ctx.out, device=ctx.device, log=ctx.log,
                          progress=lambda it, total=None, desc=None: ctx.progress(it, total, desc))
