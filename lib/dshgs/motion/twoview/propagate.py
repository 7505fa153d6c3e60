"""Carrying dynamic labels along the matches into neighbouring frames.

Why: a moving object is not inconsistent in every pair. While its motion happens to run
along the epipolar lines (an object moving parallel to the camera for a few frames) its
matches are consistent, and an instance seen only in those frames is called static (on
the synth courtyard a box is missed in 5 of 24 frames this way). Its matches still link
it to the frames where it was caught: a region of frame j most of whose matches come from
dynamic pixels of frame i is the same moving surface.

    masks = propagate(masks, pairs, id_maps, scale_xy, min_votes=8, min_frac=0.5)

For every pair (i, j) and both directions, each match votes for the instance under its
point in the target frame, "dynamic" when its point in the source frame lies in the
source's dynamic mask. An instance of frame t whose votes (>= min_votes) are at least
min_frac dynamic becomes dynamic in frame t (in that frame only; labels are carried one
step, from the masks before propagation, so nothing runs away along a chain).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .density import count_at, ids_at


def propagate(masks: Sequence[np.ndarray], links: Sequence[tuple[int, int, np.ndarray, np.ndarray]],
              id_maps: Sequence[np.ndarray], scale_xy: tuple[float, float],
              min_votes: int = 8, min_frac: float = 0.5, n_ids: int | None = None
              ) -> tuple[list[np.ndarray], int]:
    """(new masks, number of (frame, instance) regions added).

    masks:   T bool [h,w] dynamic masks at the id maps' resolution.
    links:   (i, j, ptsA [N,2], ptsB [N,2]) matches between frames i and j, frame pixels.
    id_maps: T [h,w] instance ids; scale_xy: mask pixels per frame pixel; n_ids: max id + 1
    (found from the id maps when not given)."""
    T = len(masks)
    if n_ids is None:
        n_ids = int(max(int(np.asarray(m).max(initial=0)) for m in id_maps)) + 1
    # every vote as a (target frame, instance) key, counted once at the end: no [T, n_ids]
    # tables (ids accumulate over a clip, so those grew with frames squared)
    keys, dyn_keys = [], []
    for i, j, a, b in links:
        for src, dst, ps, pd in ((i, j, a, b), (j, i, b, a)):
            h, w = masks[src].shape
            col = np.clip(np.floor(ps[:, 0] * scale_xy[0]).astype(np.int64), 0, w - 1)
            row = np.clip(np.floor(ps[:, 1] * scale_xy[1]).astype(np.int64), 0, h - 1)
            from_dyn = masks[src][row, col]
            k = ids_at(pd, np.asarray(id_maps[dst]), scale_xy) + dst * n_ids
            keys.append(k)
            dyn_keys.append(k[from_dyn])
    out, added = list(masks), 0
    if not keys:
        return out, added
    key, votes = np.unique(np.concatenate(keys), return_counts=True)
    dyn_votes = count_at(key, np.concatenate(dyn_keys))
    ok = (votes >= min_votes) & (dyn_votes >= min_frac * np.maximum(votes, 1)) & (key % n_ids != 0)
    cand_frame, cand_id = np.divmod(key[ok], n_ids)
    for t in np.unique(cand_frame):
        cand = cand_id[cand_frame == t]
        ids = np.asarray(id_maps[t])
        already = count_at(cand, ids[masks[t]].ravel().astype(np.int64))
        area = count_at(cand, ids.ravel().astype(np.int64))
        new = cand[already < 0.5 * np.maximum(area, 1)]
        added += len(new)
        if len(new):
            out[t] = masks[t] | np.isin(ids, new)
    return out, added
