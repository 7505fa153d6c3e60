"""Long clips: which frames COLMAP's mapper sees, and which image pairs are matched.

Incremental mapping costs far more than linear in the frames it holds (every registration
triangulates and bundle-adjusts against the growing model), so a 1,800-frame video is mapped
on at most `max_sfm_frames` of its frames: a budget spread evenly over the clip, first and
last frame kept (consecutive frames of a video overlap almost entirely; an even spread keeps
the overlap between kept neighbours as even as the camera's speed allows). Every other frame
is registered to the finished model afterwards (register.py), so it still gets a real camera.

Matching stays linear in the frames: the kept frames are matched sequentially among
themselves (each with its `overlap` next kept frames plus those 2, 4, 8, ... kept frames
ahead, as COLMAP's sequential matcher with quadratic overlap), and each left-out frame with
its `per_side` nearest kept frames before and after it: at most
n_kept * 2 * overlap + n_left_out * 2 * per_side pairs.

    keep = select_frames(n, max_frames)             # sorted frame indices
    pairs = mapping_pairs(keep, overlap)            # [(i, j)] frame indices, i < j
    more = registration_pairs(n, keep, per_side)
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def select_frames(n: int, max_frames: int) -> list[int]:
    """Frame indices the mapper gets: all when max_frames is 0 or n <= max_frames, else
    max_frames of them evenly spread, frames 0 and n-1 included."""
    if max_frames <= 0 or n <= max_frames:
        return list(range(n))
    keep = np.unique(np.round(np.linspace(0, n - 1, max(2, int(max_frames)))).astype(np.int64))
    return [int(k) for k in keep]


def mapping_pairs(keep: list[int], overlap: int) -> list[tuple[int, int]]:
    """Sequential pairs among the kept frames: each with its `overlap` successors among them
    and the ones 2^b kept frames ahead (b < overlap), as frame-index pairs (i < j)."""
    out: set[tuple[int, int]] = set()
    m = len(keep)
    for a in range(m):
        steps = set(range(1, int(overlap) + 1)) | {2 ** b for b in range(int(overlap))}
        for s in steps:
            if a + s < m:
                out.add((keep[a], keep[a + s]))
    return sorted(out)


def registration_pairs(n: int, keep: list[int], per_side: int) -> list[tuple[int, int]]:
    """Each left-out frame with its `per_side` nearest kept frames before and after it."""
    kept = np.asarray(keep, np.int64)
    keep_set = set(keep)
    out: list[tuple[int, int]] = []
    for t in range(n):
        if t in keep_set:
            continue
        pos = int(np.searchsorted(kept, t))
        near = list(kept[max(0, pos - per_side):pos]) + list(kept[pos:pos + per_side])
        out += [(min(t, int(k)), max(t, int(k))) for k in near]
    return sorted(set(out))


def mapped_pairs(keep: list[int], matcher: str, overlap: int) -> list[tuple[int, int]]:
    """The pairs of the mapped frames `keep` as COLMAP's matchers pick them: "exhaustive"
    (all of them) or "sequential" (mapping_pairs)."""
    return (mapping_pairs(keep, overlap) if matcher == "sequential" else
            [(a, b) for k, a in enumerate(keep) for b in keep[k + 1:]])


def match_pairs(n: int, keep: list[int], matcher: str, overlap: int, per_side: int) -> list[tuple[int, int]]:
    """Every pair stage 04 matches: mapped_pairs, plus each left-out frame with its nearest
    mapped ones (registration_pairs)."""
    return sorted(set(mapped_pairs(keep, matcher, overlap)) | set(registration_pairs(n, keep, per_side)))


def write_pair_list(path: Path, names: list[str], pairs: list[tuple[int, int]]) -> Path:
    """COLMAP's match list: one 'name_i name_j' line per pair."""
    path = Path(path)
    path.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
    return path
