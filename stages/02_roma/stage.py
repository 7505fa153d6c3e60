"""Stage 02: matches between frames t and t + Δt (paper §3.1, "Matching-based classifier").

For every pair (t, t + delta), t = 0, stride, 2 stride, ...: matches with a certainty,
sampled by certainty as RoMa does; dense backends also keep a low-resolution warp.

The one contract (dshgs.stage): `dshgs.match.run.run(inputs, out, cfg, ctx)` with cfg a
`MatchConfig` (lib/dshgs/match/config.py: every param, its default, meaning, range and rules).
Heavy imports stay inside run(): the runner loads every stage module for each command."""
from __future__ import annotations

from dshgs.match.config import MatchConfig
from dshgs.params import check, defaults

VERSION = 3
INPUTS = ["source"]
OUTPUTS = ["pairs/", "pairs.json", "matches.png"]
CONFIG = MatchConfig
PARAMS = defaults(CONFIG)


def check_params(params: dict) -> None:
    """Ranges, choices and the rules across params (cheap: called for every command)."""
    check(CONFIG, params, "02_roma")


def run(ctx) -> dict:
    from dshgs.match.run import run

    return ctx.call(run, CONFIG)
