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
    """What one side of one pair says about the instances seen in its frame (sparse: only
    the ids present, so T frames x K instances never become a dense [T,K] block).

    frame:   the frame whose mask was tested.
    pair:    (i, j).
    ids:     [m] sorted ids present in `frame` (area > 0; 0 = background, unused).
    area:    [m] mask pixels of each of those ids in `frame` (frame pixels).
    n_all:   [m] matches whose point in `frame` falls in each id.
    n_cons:  [m] of those, the ones consistent with the pair's background model.
    frame_density: consistent matches per pixel over the whole frame (normalises density_rel).
    """

    frame: int
    pair: tuple[int, int]
    ids: np.ndarray
    area: np.ndarray
    n_all: np.ndarray
    n_cons: np.ndarray
    frame_density: float


def count_at(ids: np.ndarray, values: np.ndarray) -> np.ndarray:
    """How often each of the sorted unique `ids` [m] occurs in `values` [N] (values not in
    `ids` are ignored): a bincount over only the ids present, O(N log m)."""
    out = np.zeros(len(ids), np.int64)
    if len(values) == 0 or len(ids) == 0:
        return out
    pos = np.searchsorted(ids, values)
    ok = pos < len(ids)
    ok[ok] = ids[pos[ok]] == values[ok]
    np.add.at(out, pos[ok], 1)
    return out


def observe(frame: int, pair: tuple[int, int], points: np.ndarray, consistent: np.ndarray,
            id_map: np.ndarray, n_ids: int | None = None, scale_xy: tuple[float, float] = (1.0, 1.0)
            ) -> Observation:
    """Count matches per instance for one side of a pair (see module docstring).

    points [N,2] pixels in `frame`; consistent bool [N]; id_map [H,W]; n_ids (max id + 1)
    is not needed any more (kept for callers that pass it).
    """
    ids = ids_at(points, id_map, scale_xy)
    present, area = np.unique(id_map.ravel().astype(np.int64), return_counts=True)
    n_all = count_at(present, ids).astype(np.float64)
    n_cons = count_at(present, ids[consistent]).astype(np.float64)
    # area in frame pixels so densities are per frame pixel whatever the mask resolution
    px_per_mask_px = 1.0 / (scale_xy[0] * scale_xy[1])
    area = area.astype(np.float64) * px_per_mask_px
    frame_px = id_map.size * px_per_mask_px
    return Observation(frame, pair, present, area, n_all, n_cons, float(consistent.sum()) / frame_px)


@dataclass
class InstanceDensity:
    """Eq. 1 for one instance.

    density:     mean over observations of consistent matches per mask pixel (the paper's).
    density_rel: mean over observations of density / frame_density (1 = as dense as the frame).
    ratio:       pooled consistent / all matches inside the mask (nan when no match at all).
    pairs_used:  observations (pair sides) where the instance was seen.
    pairs_inconsistent: observations with at least one inconsistent match inside.
    evidence_pairs: of those, the most whose pairs' frame intervals [i, j] do not overlap
                 (they may touch): the independent pieces of evidence. A dense matcher
                 chains its flow through the frames between i and j, so the pairs (30, 35),
                 (31, 36), (32, 37) share the step flows 32 -> 35 and one failure there is
                 wrong in all three: one piece of evidence, not three (independent_pairs).
    seen_pairs:  the most pairs with disjoint intervals that saw the instance with a match at
                 all: how many independent readings it could have had (a short-lived
                 instance, seen by one, can only ever give one).
    """

    id: int
    density: float
    density_rel: float
    ratio: float
    pairs_used: int
    n_all: int
    n_cons: int
    per_pair: list = field(default_factory=list)
    pairs_inconsistent: int = 0
    evidence_pairs: int = 0
    seen_pairs: int = 0

    def replicated(self, min_pairs: int) -> bool:
        """Inconsistent matches in at least min_pairs independent pairs."""
        return self.evidence_pairs >= min_pairs

    def short_lived(self, min_pairs: int) -> bool:
        """Seen by fewer independent pairs than min_pairs, and inconsistent in all of them:
        replication is not possible, its one reading is all the evidence there is."""
        # evidence_pairs counts a subset of the pairs seen_pairs counts: never more
        return 0 < self.evidence_pairs == self.seen_pairs < min_pairs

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


def independent_pairs(pairs) -> int:
    """The most pairs (i, j) whose frame intervals [min, max] do not overlap (touching at a
    frame is allowed: (0, 5) and (5, 10) share no step flow); greedy by interval end, which
    is optimal for interval scheduling."""
    count, end = 0, -np.inf
    for lo, hi in sorted(((min(i, j), max(i, j)) for i, j in pairs), key=lambda x: x[1]):
        if lo >= end:
            count, end = count + 1, hi
    return count


def aggregate(observations: list[Observation], ids: list[int], quantile: float = 1.0
              ) -> dict[int, InstanceDensity]:
    """Average every instance's per-pair densities over the pairs where it is seen (area > 0);
    its ratio pools the observations with the lowest ratios that hold `quantile` of its
    matches (see low_ratio; 1 = all). One pass over the observations' entries, grouped by
    id (in observation order), not one scan of every observation per id."""
    if observations:
        k_all = np.concatenate([ob.ids for ob in observations])
        ob_of = np.concatenate([np.full(len(ob.ids), n, np.int64) for n, ob in enumerate(observations)])
        area = np.concatenate([ob.area for ob in observations])
        n_all_e = np.concatenate([ob.n_all for ob in observations])
        n_cons_e = np.concatenate([ob.n_cons for ob in observations])
        fd = np.array([ob.frame_density for ob in observations])[ob_of]
        keep = area > 0
        k_all, ob_of, area, n_all_e, n_cons_e, fd = (a[keep] for a in (k_all, ob_of, area, n_all_e,
                                                                        n_cons_e, fd))
        order = np.argsort(k_all, kind="stable")  # stable: each id's entries in observation order
        k_all, ob_of, area, n_all_e, n_cons_e, fd = (a[order] for a in (k_all, ob_of, area, n_all_e,
                                                                         n_cons_e, fd))
        dens_e = n_cons_e / area
        rel_e = np.where(fd > 0, dens_e / np.where(fd > 0, fd, 1.0), 0.0)
    else:
        k_all = np.zeros(0, np.int64)
    out = {}
    for k in ids:
        a, b = np.searchsorted(k_all, k, "left"), np.searchsorted(k_all, k, "right")
        n_all = n_cons = 0.0
        per = []
        if b > a:
            n_cons, n_all = low_ratio(n_all_e[a:b], n_cons_e[a:b], quantile)
            per = [(observations[o].pair[0], observations[o].pair[1], observations[o].frame, float(d))
                   for o, d in zip(ob_of[a:b], dens_e[a:b])]
        out[k] = InstanceDensity(
            id=k,
            density=float(np.mean(dens_e[a:b])) if b > a else float("nan"),
            density_rel=float(np.mean(rel_e[a:b])) if b > a else float("nan"),
            ratio=float(n_cons / n_all) if n_all > 0 else float("nan"),
            pairs_used=int(b - a), n_all=int(n_all), n_cons=int(n_cons), per_pair=per,
            pairs_inconsistent=int(np.sum(n_all_e[a:b] > n_cons_e[a:b])) if b > a else 0,
            evidence_pairs=independent_pairs([observations[o].pair for o, bad in
                                              zip(ob_of[a:b], n_all_e[a:b] > n_cons_e[a:b]) if bad]),
            seen_pairs=independent_pairs([observations[o].pair for o, seen in
                                          zip(ob_of[a:b], n_all_e[a:b] > 0) if seen]))
    return out
