"""Finer mask candidates for Eq. 1: superpixels inside each instance, judged per frame.

Why: the weights-free instance masks of stage 01 drift (one id covers the object in some
frames and background in others) and merge an object with the background next to it, so one
verdict per instance track is wrong for part of it (oracle J of per-instance verdicts on the
classical DAVIS masks: 0.52). Here a candidate is, in frame t, the part of instance k that
falls in one SLIC superpixel (it never crosses an instance boundary nor a colour edge). Its
matches (every pair side that tests frame t) are few, so its ratio is shrunk towards the
ratio of its instance pooled over the frames t - window .. t + window (the instance's own
Eq. 1 ratio, made local in time so that a drifting id is judged where it is now):

    ratio_c = (consistent_c + shrink * ratio_k(t)) / (all_c + shrink)

and the candidate is dynamic when ratio_c < tau_ratio and its instance's windowed ratio is
under `gate` (a few inconsistent matches at a textureless or border spot of an instance that
is static everywhere else do not make a moving part). An instance with no match in the
window has ratio_k = 1 (static: nothing is called dynamic without evidence), and with
`evidenced` (classify.py: inconsistent matches in at least `min_evidence_pairs` pair sides
over the track) only the candidates of an evidenced instance can be dynamic.
The decision still comes only from the background model's verdict on matches (epipolar or,
in degenerate pairs, homography), aggregated per mask as in Eq. 1; the superpixels only
choose the masks.
"""
from __future__ import annotations

from typing import Callable, Sequence

import cv2
import numpy as np

from .density import count_at, ids_at


def superpixels(image: np.ndarray, size: int) -> np.ndarray:
    """SLIC (ximgproc, SLICO) labels [h,w] int32 of an RGB uint8 image, superpixel side `size`."""
    lab = cv2.cvtColor(image, cv2.COLOR_RGB2Lab)
    slic = cv2.ximgproc.createSuperpixelSLIC(lab, algorithm=cv2.ximgproc.SLICO,
                                             region_size=int(size), ruler=10.0)
    slic.iterate(4)
    slic.enforceLabelConnectivity(max(4, int(size) ** 2 // 4))
    return slic.getLabels().astype(np.int32)


def candidates(image: np.ndarray, idm: np.ndarray, superpixel_px: int, n_ids: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """(cand [h,w] candidate label per pixel, inst [C] the instance id of each candidate):
    a candidate is one instance's part inside one SLIC superpixel of `image` (RGB uint8 at
    the id map's size)."""
    h, w = idm.shape
    sp = superpixels(image, superpixel_px).astype(np.int64)
    _, cand = np.unique(sp * n_ids + idm, return_inverse=True)
    cand = cand.reshape(h, w)
    inst = np.zeros(int(cand.max()) + 1, np.int64)
    inst[cand.ravel()] = idm.ravel()
    return cand, inst


def window_ratio(n_all: np.ndarray, n_cons: np.ndarray, window: int) -> np.ndarray:
    """[T,K] per-frame counts -> [T,K] ratio pooled over frames t-window..t+window
    (1.0 where the window holds no match: static unless shown otherwise)."""
    def pooled(a):
        c = np.cumsum(np.pad(a, ((1, 0), (0, 0))), axis=0)
        T = a.shape[0]
        lo = np.clip(np.arange(T) - window, 0, T)
        hi = np.clip(np.arange(T) + window + 1, 0, T)
        return c[hi] - c[lo]
    A, C = pooled(n_all), pooled(n_cons)
    return np.where(A > 0, C / np.maximum(A, 1), 1.0)


def fine_masks(id_maps: Sequence[np.ndarray], sides: Sequence[list], n_ids: int,
               image: Callable[[int], np.ndarray], scale_xy: tuple[float, float], *,
               superpixel_px: int, window: int, shrink: float, tau_ratio: float,
               gate: float = 1.0, static_ratio: float = 1.01, static_matches: int = 5,
               evidenced: np.ndarray | None = None
               ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, list[np.ndarray]]:
    """Dynamic masks from fine candidates.

    id_maps: T arrays [h,w] (instance ids); sides[t]: list of (points [N,2] frame pixels,
    consistent [N] bool) of every usable pair side that tests frame t; image(t): RGB uint8
    (any size: resized to [h,w]); scale_xy: id-map pixels per frame pixel.
    Returns (masks: T bool [h,w], dyn_area [K] dynamic pixels per instance over the video,
    area [K] pixels per instance over the video, static: T bool [h,w] candidates whose own matches (at least
    static_matches) are at least static_ratio consistent: clearly static whatever their
    instance says). evidenced [K] bool (optional): the instances whose candidates may be
    dynamic at all (None: every instance).
    """
    T = len(id_maps)
    # per frame, the match counts of the ids present only (sparse: ids accumulate over a
    # clip, so a dense [T, n_ids] table grew with frames squared)
    counts = []
    for t in range(T):
        idm = np.asarray(id_maps[t])
        present = np.unique(idm.ravel().astype(np.int64))
        a, c = np.zeros(len(present), np.int64), np.zeros(len(present), np.int64)
        for pts, cons in sides[t]:
            k = ids_at(pts, idm, scale_xy)
            a += count_at(present, k)
            c += count_at(present, k[cons])
        counts.append((present, a, c))
    masks, dyn_area, area, static = [], np.zeros(n_ids), np.zeros(n_ids), []
    for t in range(T):
        idm = np.asarray(id_maps[t]).astype(np.int64)
        present, prior_t = _window_ratio_at(counts, t, int(window))
        h, w = idm.shape
        img = image(t)
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        cand, inst = candidates(img, idm, superpixel_px, n_ids)
        C = len(inst)
        ca, cc = np.zeros(C), np.zeros(C)
        for pts, cons in sides[t]:
            c = ids_at(pts, cand, scale_xy)  # label 0 outside the image: counted, harmless
            ok = _inside(pts, (w, h), scale_xy)
            ca += np.bincount(c[ok], minlength=C)[:C]
            cc += np.bincount(c[ok & cons], minlength=C)[:C]
        prior_c = prior_t[np.searchsorted(present, inst)]  # every candidate's id is present
        r = (cc + shrink * prior_c) / (ca + shrink) if shrink > 0 else \
            np.where(ca > 0, cc / np.maximum(ca, 1), prior_c)
        dyn = (r < tau_ratio) & (inst > 0) & (prior_c < gate)
        if evidenced is not None:
            dyn &= evidenced[inst]
        m = dyn[cand]
        masks.append(m)
        sure = (ca >= static_matches) & (cc >= static_ratio * np.maximum(ca, 1))
        static.append(sure[cand])
        u, n_px = np.unique(idm.ravel(), return_counts=True)
        area[u] += n_px
        u, n_px = np.unique(idm[m], return_counts=True)
        dyn_area[u] += n_px
    return masks, dyn_area, area, static


def _window_ratio_at(counts: list, t: int, window: int) -> tuple[np.ndarray, np.ndarray]:
    """window_ratio's row t for the ids present in frame t only: (ids [m], ratio [m]) from
    the sparse per-frame counts (ids, all, consistent) of frames t-window..t+window."""
    present = counts[t][0]
    A = np.zeros(len(present), np.int64)
    C = np.zeros(len(present), np.int64)
    for s in range(max(0, t - window), min(len(counts), t + window + 1)):
        ids, a, c = counts[s]
        pos = np.searchsorted(ids, present)
        hit = pos < len(ids)
        hit[hit] = ids[pos[hit]] == present[hit]
        A[hit] += a[pos[hit]]
        C[hit] += c[pos[hit]]
    return present, np.where(A > 0, C / np.maximum(A, 1), 1.0)


def _inside(pts: np.ndarray, wh: tuple[int, int], scale_xy) -> np.ndarray:
    col = np.floor(pts[:, 0] * scale_xy[0])
    row = np.floor(pts[:, 1] * scale_xy[1])
    return (col >= 0) & (col < wh[0]) & (row >= 0) & (row < wh[1])
