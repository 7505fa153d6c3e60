"""Objects proposed by a saliency mask over the classical instances, tracked through the video.

Saliency is not motion: a salient region is a candidate object, never a verdict (stage 03
judges every instance, salient or not). Per frame t:
  1. salient mask (a model's, on keyframes; between them the previous objects carried along
     the flow), its holes and islands under `min_px` removed; each connected part is a candidate.
  2. The previous frame's objects are pulled into frame t along the dense flow (t -> t-1). Each
     previous object goes to the part that holds most of its carried pixels (if that is
     >= min_px or half of them). A part that receives none is a new object; one previous
     object, its id; several (objects that now touch): the part is split between them on the
     classical instance edges: each classical region's piece of the part goes to the object
     whose carried pixels are most of it, a piece none of them reaches goes to the nearest.
  3. Pixels outside the salient mask keep their classical instance; the leftover of a classical
     region outside the mask smaller than min_px (a fringe along the salient edge) gets id 0.
Final ids are numbered in order of first appearance; each records which cue formed it.
"""
from __future__ import annotations

from typing import Callable

import cv2
import numpy as np
from scipy import ndimage

from .amg import remove_small
from .classical import pull_ids


def _owners(parts: np.ndarray, n: int, carried: np.ndarray, min_px: float) -> dict[int, list[int]]:
    """Part label (1..n-1) -> the previous ids it takes: each id goes to the part holding most of
    its carried pixels, when that is >= min_px or half of the id's carried pixels."""
    owners: dict[int, list[int]] = {c: [] for c in range(1, n)}
    sel = (parts > 0) & (carried > 0)
    if not sel.any():
        return owners
    total = dict(zip(*np.unique(carried[carried > 0], return_counts=True)))
    span = int(carried.max()) + 1
    pairs, counts = np.unique(parts[sel].astype(np.int64) * span + carried[sel], return_counts=True)
    best: dict[int, tuple[int, int]] = {}
    for key, k in zip(pairs.tolist(), counts.tolist()):
        c, p = divmod(key, span)
        if (k >= min_px or 2 * k >= total[p]) and k > best.get(p, (0, 0))[1]:
            best[p] = (c, k)
    for p in sorted(best):
        owners[best[p][0]].append(p)
    return owners


def split_between(part: np.ndarray, ids: list[int], regions: np.ndarray, carried: np.ndarray) -> np.ndarray:
    """int64 [H,W]: the pixels of bool mask `part` divided between previous `ids` along the
    edges of `regions` (int [H,W]); each region's piece to the id most of its carried pixels
    have, pieces without any to the nearest assigned pixel's id; 0 outside `part`."""
    ys, xs = np.nonzero(part)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    m, reg, car = part[y0:y1, x0:x1], regions[y0:y1, x0:x1], carried[y0:y1, x0:x1]
    car = np.where(np.isin(car, ids) & m, car, 0)
    got = np.zeros(m.shape, np.int64)
    for r in np.unique(reg[m]).tolist():
        piece = m & (reg == r)
        votes = car[piece]
        votes = votes[votes > 0]
        if votes.size:
            u, c = np.unique(votes, return_counts=True)
            got[piece] = u[np.argmax(c)]  # ties: the smaller id (np.unique sorts)
    todo = m & (got == 0)
    if todo.any():
        _, (iy, ix) = ndimage.distance_transform_edt(got == 0, return_indices=True)
        got[todo] = got[iy[todo], ix[todo]]
    out = np.zeros(part.shape, np.int64)
    out[y0:y1, x0:x1] = got
    return out


def propose_objects(salient: np.ndarray, regions: np.ndarray, carried: np.ndarray, next_id: int,
                    min_px: float) -> tuple[np.ndarray, int]:
    """One frame. salient bool [H,W]; regions: classical ids [H,W]; carried: the previous
    objects pulled into this frame [H,W] (0 = none). Returns object ids int64 [H,W] (0 outside
    the cleaned salient mask) and the next free object id."""
    salient = remove_small(remove_small(salient, min_px, "holes"), min_px, "islands")
    n, parts = cv2.connectedComponents(salient.astype(np.uint8), connectivity=8)
    out = np.zeros(salient.shape, np.int64)
    for c, ids in _owners(parts, n, carried, min_px).items():
        m = parts == c
        if not ids:
            out[m] = next_id
            next_id += 1
        elif len(ids) == 1:
            out[m] = ids[0]
        else:
            out[m] = split_between(m, ids, regions, carried)[m]
    return out, next_id


def track_objects(frames: list[np.ndarray], regions: np.ndarray, salient_of: Callable[[int], np.ndarray],
                  every: int, min_px: float, progress=lambda it, **kw: it) -> np.ndarray:
    """Object ids int64 [T,H,W] through the video. salient_of(t) -> bool [H,W] runs on the
    keyframes t % every == 0; frames in between take the previous objects along the flow."""
    T = len(frames)
    objects = np.zeros(regions.shape, np.int64)
    # MEDIUM, not the classical backend's FAST: objects ride on this flow alone between keyframes,
    # and FAST misses whole-object shifts of a few px on weak texture; ~25 ms a frame at 480x270
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    grays = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    next_id = 1
    for t in progress(range(T), total=T, desc="salient objects"):
        carried = (pull_ids(objects[t - 1], dis.calc(grays[t], grays[t - 1], None)) if t > 0
                   else np.zeros(regions.shape[1:], np.int64))
        if t % every == 0:
            objects[t], next_id = propose_objects(salient_of(t), regions[t], carried, next_id, min_px)
        else:
            objects[t] = carried
    return objects


def combine(objects: np.ndarray, regions: np.ndarray, min_px: float,
            object_source: str = "isnet") -> tuple[np.ndarray, dict[int, str]]:
    """uint32 ids [T,H,W] and {id: object_source | "classical"}: objects where they are, classical
    regions elsewhere (a region's leftover outside the objects under min_px -> 0); ids
    numbered 1.. in order of first appearance, objects of a frame before its regions."""
    T = objects.shape[0]
    ids = np.zeros(objects.shape, np.uint32)
    luts = {object_source: np.zeros(int(objects.max()) + 1, np.uint32),
            "classical": np.zeros(int(regions.max()) + 1, np.uint32)}
    sources: dict[int, str] = {}
    for t in range(T):
        sal = objects[t] > 0
        left = np.bincount(regions[t][~sal].ravel(), minlength=len(luts["classical"]))
        keep = ~sal & (left[regions[t]] >= min_px) & (regions[t] > 0)
        for src, lab, m in ((object_source, objects[t], sal), ("classical", regions[t], keep)):
            lut = luts[src]
            for k in np.unique(lab[m]).tolist():
                if not lut[k]:
                    lut[k] = len(sources) + 1
                    sources[int(lut[k])] = src
            ids[t][m] = lut[lab[m]]
    return ids, sources
