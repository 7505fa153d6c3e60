"""Self-calibration of the focal length from the pairs' matches, for videos without
intrinsics.

Why: the essential matrix is the strongest background model (5 degrees of freedom against
the fundamental matrix's 7, which also absorbs some object motion), but only with the right
K. A guessed focal (1.2 x the longer side) that is 40 % off leaves the static matches with a
systematic residual, the adaptive threshold grows with it and moving objects pass as
consistent: on the synth courtyard J falls from 0.77 (true K) to 0.38 (guess).

Method: for focal candidates on a geometric grid (principal point at the centre, square
pixels), fit E on a few evenly spaced pairs and score it with the MSAC cost
mean(min(r^2, thr^2)) / thr^2 of its Sampson residuals r (lower = the background fits
better). The right focal fits the static background best; the scores are smoothed over
the grid and the minimum is refined with a parabola in log focal. A flat or noisy curve
(the ends of the grid hardly above the minimum: pure rotation, too little parallax, too
few matches) says nothing about the focal: then None is returned and the caller keeps its
guess (and says so).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...geometry import epipolar as ep

GRID = np.geomspace(0.4, 3.0, 19)  # focal / longer side: about 18 to 100 degrees of view


@dataclass
class FocalEstimate:
    """focal: px, or None when the curve does not say (then `reason` says why).
    grid: the candidates (px); cost: their smoothed MSAC cost; pairs: how many pairs."""

    focal: float | None
    reason: str
    grid: list = field(default_factory=list)
    cost: list = field(default_factory=list)
    pairs: int = 0


def _cost(pairs, K: np.ndarray, thr: float) -> float:
    total = 0.0
    for k, (a, b) in enumerate(pairs):
        E, _ = ep.estimate_essential(a, b, K, thr, "magsac", max_iters=2000, seed=k,
                                     refine=False)
        if E is None:
            total += 1.0
            continue
        r = ep.sampson_distance(ep.fundamental_from_essential(E, K), a, b)
        total += float(np.mean(np.minimum(r * r, thr * thr))) / (thr * thr)
    return total / max(len(pairs), 1)


def self_calibrate(pairs: list[tuple[np.ndarray, np.ndarray]], width: int, height: int,
                   threshold_px: float, probes: int = 6, points: int = 1500,
                   min_prominence: float = 0.25, min_contrast: float = 1.5) -> FocalEstimate:
    """The focal (px) that best explains the background of `pairs` (see module docstring).

    pairs: (ptsA [N,2], ptsB [N,2]) pixels, COLMAP convention; `probes` evenly spaced ones
    are used, each with at most `points` evenly spaced matches. threshold_px: the models'
    inlier threshold. The focal is observable when the minimum lies below both ends of the
    curve by min_prominence x the curve's range, or both ends cost min_contrast x the
    minimum; else None."""
    usable = [(np.asarray(a, np.float64), np.asarray(b, np.float64)) for a, b in pairs
              if len(a) >= 30]
    if not usable:
        return FocalEstimate(None, "no pair with 30 matches")
    pick = np.unique(np.linspace(0, len(usable) - 1, min(probes, len(usable))).round().astype(int))
    probe = []
    for k in pick:
        a, b = usable[k]
        sub = np.unique(np.linspace(0, len(a) - 1, min(points, len(a))).astype(int))
        probe.append((a[sub], b[sub]))
    side = float(max(width, height))
    grid = GRID * side
    raw = np.array([_cost(probe, np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]]),
                          threshold_px) for f in grid])
    cost = np.convolve(np.pad(raw, 1, mode="edge"), np.ones(3) / 3, mode="valid")
    i = int(np.argmin(cost))
    spread = float(cost.max() - cost.min())
    base = dict(grid=[round(float(g), 2) for g in grid], cost=[round(float(c), 5) for c in cost],
                pairs=len(probe))
    if i in (0, len(cost) - 1):
        return FocalEstimate(None, f"the best focal is at the end of the grid "
                                   f"({GRID[i]:.2f} x the longer side)", **base)
    ends = min(cost[0], cost[-1])
    # a real minimum stands out of the curve's range (moving objects and bad matches add a
    # constant cost to every focal) or, on a curve that turns down again at the far end,
    # out of its own level
    if spread <= 1e-6 or (ends - cost[i] < min_prominence * spread
                          and ends < min_contrast * cost[i]):
        return FocalEstimate(None, "the fit hardly depends on the focal (too little parallax)",
                             **base)
    # parabola through the three smoothed costs around the minimum, in log focal
    y0, y1, y2 = cost[i - 1], cost[i], cost[i + 1]
    den = y0 - 2 * y1 + y2
    off = 0.5 * (y0 - y2) / den if den > 0 else 0.0
    step = np.log(GRID[1] / GRID[0])
    focal = float(grid[i] * np.exp(np.clip(off, -0.5, 0.5) * step))
    return FocalEstimate(focal, f"{focal / side:.2f} x the longer side from {len(probe)} pairs",
                         **base)
