"""Stage 02's pair matches chained into multi-frame tracks (for the multi-view motion test).

    tracks = chain_tracks(pairs, id_maps, (W, H), max_len=5, per_start=1500)
    tracks.xy [N,L,2] pixels (COLMAP convention, NaN after a track ends), tracks.frame [N,L]
    (-1 after the end), tracks.region [N] (the stage-01 instance id the track lives in).

A track starts at the sampled matches of a pair (i, j) and continues through the pair that
starts at j: the match of that pair nearest to the track's point in frame j (a Voronoi
lookup over the pair's own samples) gives the next position, displaced by that match's
flow. The neighbour must lie within `radius_px` and on the same instance of stage 01 as the
track, so a track never hops across an object boundary (where the flow jumps); a track that
finds no such neighbour, lands on another instance, or leaves the frame ends there.
The lookup needs only the sampled matches, so it works for every 02 backend.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Tracks:
    """xy [N,L,2] float64 pixels (NaN where absent); frame [N,L] int (-1 where absent);
    region [N] int instance id (0 = no instance); length [N] observations."""

    xy: np.ndarray
    frame: np.ndarray
    region: np.ndarray

    @property
    def length(self) -> np.ndarray:
        return (self.frame >= 0).sum(1)

    def __len__(self) -> int:
        return len(self.region)


class _Lookup:
    """Nearest sampled match of one pair, for any pixel of its first frame."""

    def __init__(self, ptsA: np.ndarray, ptsB: np.ndarray, W: int, H: int):
        self.ptsA, self.disp = ptsA, ptsB - ptsA
        col = np.clip(np.floor(ptsA[:, 0]).astype(int), 0, W - 1)
        row = np.clip(np.floor(ptsA[:, 1]).astype(int), 0, H - 1)
        seeds = np.ones((H, W), np.uint8)
        seeds[row, col] = 0
        # labels: the connected zero pixel each pixel is nearest to; map label -> match index
        _, labels = cv2.distanceTransformWithLabels(seeds, cv2.DIST_L2, 5,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
        index_of_label = np.full(int(labels.max()) + 1, -1, np.int64)
        index_of_label[labels[row, col]] = np.arange(len(ptsA))
        self.nearest = index_of_label[labels]  # [H,W] match index nearest to each pixel

    def __call__(self, xy: np.ndarray, W: int, H: int) -> tuple[np.ndarray, np.ndarray]:
        """(index of the nearest match [n] (-1: none), its distance [n] px)."""
        col = np.clip(np.floor(xy[:, 0]).astype(int), 0, W - 1)
        row = np.clip(np.floor(xy[:, 1]).astype(int), 0, H - 1)
        k = self.nearest[row, col]
        d = np.where(k >= 0, np.linalg.norm(self.ptsA[np.maximum(k, 0)] - xy, axis=1), np.inf)
        return k, d


def _ids_at(id_map: np.ndarray, xy: np.ndarray, scale_xy: tuple[float, float]) -> np.ndarray:
    h, w = id_map.shape
    col = np.clip(np.floor(xy[:, 0] * scale_xy[0]).astype(int), 0, w - 1)
    row = np.clip(np.floor(xy[:, 1] * scale_xy[1]).astype(int), 0, h - 1)
    return id_map[row, col].astype(np.int64)


def chain_tracks(pairs: list[dict], id_maps, frame_size: tuple[int, int], *, max_len: int = 5,
                 per_start: int = 1500, radius_px: float | None = None,
                 min_certainty: float = 0.5, seed: int = 0) -> Tracks:
    """Tracks of up to `max_len` observations, seeded from at most `per_start` matches of
    every pair (evenly spread over the pair's samples, certainty >= min_certainty).

    pairs: stage 02's dicts (i, j, ptsA, ptsB, certainty). id_maps: T arrays [h,w] of stage
    01's instance ids. frame_size: (W, H) of the frames the matches live in. radius_px:
    how far the nearest match of the next pair may be (default: 1 % of the longer side,
    at least 2 px: about twice the spacing of 5000 matches over the frame)."""
    W, H = frame_size
    h, w = np.asarray(id_maps[0]).shape
    scale_xy = (w / W, h / H)
    r = float(radius_px) if radius_px is not None else max(2.0, 0.01 * max(W, H))
    clean = {}
    for pr in pairs:
        a = np.asarray(pr["ptsA"], np.float64).reshape(-1, 2)
        b = np.asarray(pr["ptsB"], np.float64).reshape(-1, 2)
        c = pr.get("certainty")
        if c is not None and min_certainty > 0 and len(np.asarray(c).reshape(-1)) == len(a):
            keep = np.asarray(c, np.float64).reshape(-1) >= min_certainty
            a, b = a[keep], b[keep]
        ok = np.isfinite(a).all(1) & np.isfinite(b).all(1)
        if ok.sum() >= 1:
            clean.setdefault(int(pr["i"]), []).append((int(pr["j"]), a[ok], b[ok]))
    # one continuation per start frame: the pair with the smallest step (stage 02 makes one)
    nxt = {i: min(v, key=lambda e: e[0]) for i, v in clean.items()}
    lookups: dict[int, _Lookup] = {}

    def lookup(i: int) -> _Lookup:
        if i not in lookups:
            _, a, b = nxt[i]
            lookups[i] = _Lookup(a, b, W, H)
        return lookups[i]

    rng = np.random.default_rng(seed)
    xs, fs, regs = [], [], []
    for i in sorted(nxt):
        j, a, b = nxt[i]
        if len(a) > per_start:
            pick = np.sort(rng.choice(len(a), per_start, replace=False))
            a, b = a[pick], b[pick]
        n = len(a)
        xy = np.full((n, max_len, 2), np.nan)
        fr = np.full((n, max_len), -1, np.int64)
        xy[:, 0], fr[:, 0] = a, i
        region = _ids_at(np.asarray(id_maps[i]), a, scale_xy)
        alive = _inside(b, W, H) & (_ids_at(np.asarray(id_maps[j]), b, scale_xy) == region)
        xy[alive, 1], fr[alive, 1] = b[alive], j
        cur, cur_f = b, j
        for step in range(2, max_len):
            if cur_f not in nxt or not alive.any():
                break
            j2 = nxt[cur_f][0]
            k, d = lookup(cur_f)(cur, W, H)
            lk = lookups[cur_f]
            ok = alive & (k >= 0) & (d <= r)
            # the neighbour must sit on the track's own instance (flow jumps at boundaries)
            ok &= _ids_at(np.asarray(id_maps[cur_f]), lk.ptsA[np.maximum(k, 0)], scale_xy) == region
            new = cur + lk.disp[np.maximum(k, 0)]
            ok &= _inside(new, W, H) & (_ids_at(np.asarray(id_maps[j2]), new, scale_xy) == region)
            xy[ok, step], fr[ok, step] = new[ok], j2
            alive, cur, cur_f = ok, new, j2
        xs.append(xy)
        fs.append(fr)
        regs.append(region)
    if not xs:
        return Tracks(np.zeros((0, max_len, 2)), np.zeros((0, max_len), np.int64),
                      np.zeros(0, np.int64))
    return Tracks(np.concatenate(xs), np.concatenate(fs), np.concatenate(regs))


def _inside(xy: np.ndarray, W: int, H: int) -> np.ndarray:
    return (xy[:, 0] >= 0) & (xy[:, 1] >= 0) & (xy[:, 0] < W) & (xy[:, 1] < H)
