"""How many steps a run plans: the rule stages 05 and 06 share (`steps_per_frame`,
`min_iterations` and `iterations` are params of both)."""
from __future__ import annotations


def planned_iterations(cfg, n_views: int) -> int:
    """Steps of a run (StaticConfig or DynamicConfig `cfg`): `iterations`, or with
    steps_per_frame > 0 that many per training view (05: `distinct_views`, a frame unless
    frames share one camera; 06: a training frame), at least min_iterations and at most
    iterations."""
    if cfg.steps_per_frame <= 0:
        return int(cfg.iterations)
    want = int(round(cfg.steps_per_frame * n_views))
    return max(min(want, cfg.iterations), min(cfg.min_iterations, cfg.iterations))
