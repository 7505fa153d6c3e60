"""Eq. 1 of the paper: the density of epipolar-consistent matches inside each instance mask.

For a pair (t, t + dt) and instance k seen at frame t with mask M_k(t) (area A_k(t) pixels):

    Density_k(t) = #{matches m consistent with the background model : x_t(m) in M_k(t)} / A_k(t)

and the instance's density is the mean over the pairs where it is seen,
(dt / T) * sum_i Density_k(t_i). "Inside the mask" uses the match's own point in the frame
whose mask is tested (x_A in frame i for side A, x_B in frame j for side B); a point at pixel
coordinates (x, y) (COLMAP convention) falls in pixel (row floor(y), col floor(x)).

A dynamic instance has FEW consistent matches (its matches violate the epipolar constraint),
but so has a static region without texture (few matches of any kind). The ratio

    ratio_k = sum_pairs consistent_k / sum_pairs all_k      (pooled over the pairs)

separates the two: low texture lowers both counts, motion lowers only the consistent one.
`density_rel` divides each pair's density by that pair's consistent-match density over the
whole frame, so that a threshold does not depend on how many matches the matcher returns.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def ids_at(points: np.ndarray, id_map: np.ndarray, scale_xy: tuple[float, float] = (1.0, 1.0)
           ) -> np.ndarray:
    """Instance id [N] under each point (0 = none, or outside the image).

    points:   [N,2] pixels, COLMAP convention, in the frame the matches live in.
    id_map:   [H,W] integer instance ids of that frame.
    scale_xy: mask pixels per frame pixel (masks may be stored at another resolution).
    """
    h, w = id_map.shape
    col = np.floor(points[:, 0] * scale_xy[0]).astype(np.int64)
    row = np.floor(points[:, 1] * scale_xy[1]).astype(np.int64)
    ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.zeros(len(points), np.int64)
    out[ok] = id_map[row[ok], col[ok]]
    return out


@dataclass
class Observation:
    """What one side of one pair says about every instance: counts indexed by instance id.

    frame:   the frame whose mask was tested.
    pair:    (i, j).
    area:    [K] mask pixels of each id in `frame` (index 0 = background, unused).
    n_all:   [K] matches whose point in `frame` falls in each id.
    n_cons:  [K] of those, the ones consistent with the pair's background model.
    frame_density: consistent matches per pixel over the whole frame (normalises density_rel).
    """

    frame: int
    pair: tuple[int, int]
    area: np.ndarray
    n_all: np.ndarray
    n_cons: np.ndarray
    frame_density: float


def observe(frame: int, pair: tuple[int, int], points: np.ndarray, consistent: np.ndarray,
            id_map: np.ndarray, n_ids: int, scale_xy: tuple[float, float] = (1.0, 1.0)
            ) -> Observation:
    """Count matches per instance for one side of a pair (see module docstring).

    points [N,2] pixels in `frame`; consistent bool [N]; id_map [H,W]; n_ids = max id + 1.
    """
    ids = ids_at(points, id_map, scale_xy)
    area = np.bincount(id_map.ravel().astype(np.int64), minlength=n_ids)[:n_ids].astype(np.float64)
    n_all = np.bincount(ids, minlength=n_ids)[:n_ids].astype(np.float64)
    n_cons = np.bincount(ids[consistent], minlength=n_ids)[:n_ids].astype(np.float64)
    # area in frame pixels so densities are per frame pixel whatever the mask resolution
    px_per_mask_px = 1.0 / (scale_xy[0] * scale_xy[1])
    area *= px_per_mask_px
    frame_px = id_map.size * px_per_mask_px
    return Observation(frame, pair, area, n_all, n_cons, float(consistent.sum()) / frame_px)


@dataclass
class InstanceDensity:
    """Eq. 1 for one instance.

    density:     mean over observations of consistent matches per mask pixel (the paper's).
    density_rel: mean over observations of density / frame_density (1 = as dense as the frame).
    ratio:       pooled consistent / all matches inside the mask (nan when no match at all).
    pairs_used:  observations (pair sides) where the instance was seen.
    """

    id: int
    density: float
    density_rel: float
    ratio: float
    pairs_used: int
    n_all: int
    n_cons: int
    per_pair: list = field(default_factory=list)


def low_ratio(n_all: np.ndarray, n_cons: np.ndarray, quantile: float) -> tuple[float, float]:
    """(consistent, all) pooled over the observations with the lowest ratios that hold
    `quantile` of the matches (1 = every observation, the plain pooled ratio).

    Why: an object moving along the epipolar lines for part of the clip (its motion
    parallel to the camera's for a few frames) is consistent in those pairs and
    inconsistent in the others; pooling all pairs averages its evidence away, while a
    static instance is consistent in (nearly) every pair, so its lowest-ratio half is still
    high. Observations are added whole, lowest ratio first, until they hold the quantile."""
    n_all = np.asarray(n_all, np.float64)
    n_cons = np.asarray(n_cons, np.float64)
    if quantile >= 1.0 or n_all.sum() <= 0:
        return float(n_cons.sum()), float(n_all.sum())
    seen = n_all > 0
    n_all, n_cons = n_all[seen], n_cons[seen]
    order = np.argsort(n_cons / n_all, kind="stable")
    cum = np.cumsum(n_all[order])
    last = int(np.searchsorted(cum, quantile * cum[-1]))  # first index reaching the quantile
    take = order[: last + 1]
    return float(n_cons[take].sum()), float(n_all[take].sum())


def aggregate(observations: list[Observation], ids: list[int], quantile: float = 1.0
              ) -> dict[int, InstanceDensity]:
    """Average every instance's per-pair densities over the pairs where it is seen (area > 0);
    its ratio pools the observations with the lowest ratios that hold `quantile` of its
    matches (see low_ratio; 1 = all)."""
    out = {}
    for k in ids:
        dens, rel, n_all, n_cons, per = [], [], 0.0, 0.0, []
        alls, conss = [], []
        for ob in observations:
            if k >= len(ob.area) or ob.area[k] <= 0:
                continue
            d = ob.n_cons[k] / ob.area[k]
            dens.append(d)
            rel.append(d / ob.frame_density if ob.frame_density > 0 else 0.0)
            alls.append(ob.n_all[k])
            conss.append(ob.n_cons[k])
            per.append((ob.pair[0], ob.pair[1], ob.frame, float(d)))
        if alls:
            n_cons, n_all = low_ratio(np.array(alls), np.array(conss), quantile)
        out[k] = InstanceDensity(
            id=k,
            density=float(np.mean(dens)) if dens else float("nan"),
            density_rel=float(np.mean(rel)) if rel else float("nan"),
            ratio=float(n_cons / n_all) if n_all > 0 else float("nan"),
            pairs_used=len(dens), n_all=int(n_all), n_cons=int(n_cons), per_pair=per)
    return out
