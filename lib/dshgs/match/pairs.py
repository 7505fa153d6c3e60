"""Which frame pairs are matched, and the per-pair NPZ format of stage 02.

pairs/{i:05d}_{j:05d}.npz holds
  ptsA [N,2] float32, ptsB [N,2] float32   pixels of frames i and j, COLMAP convention
  certainty [N] float32 in [0, 1]
  i, j                                      int64 scalars, the frame indices
  warp [h,w,2] float32, warp_certainty [h,w] float32   dense backends only: the frame-j
      pixel matched to the centre of each cell of an h x w grid over frame i
      (cell (r, c) centre = ((c + .5) W / w, (r + .5) H / h), see base.grid_centres)
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DshgsError
from .base import MatchResult


def pairs_for(num_frames: int, delta: int, stride: int = 1) -> list[tuple[int, int]]:
    """Frame pairs (t, t + delta) for t = 0, stride, 2 stride, ... while t + delta < T.

    The paper's fixed interval Δt = delta; stride thins the pairs (1 = every frame starts a
    pair). Empty when num_frames <= delta (the caller chooses what to do then)."""
    if delta < 1 or stride < 1:
        raise DshgsError(f"02_roma: delta={delta} and stride={stride} must both be >= 1")
    return [(t, t + delta) for t in range(0, max(0, num_frames - delta), stride)]


def pair_filename(i: int, j: int) -> str:
    return f"{i:05d}_{j:05d}.npz"


def pair_arrays(result: MatchResult, i: int, j: int) -> dict[str, np.ndarray]:
    """The arrays of one pair's NPZ (see the module docstring)."""
    arrays = {"ptsA": result.ptsA, "ptsB": result.ptsB, "certainty": result.certainty,
              "i": np.int64(i), "j": np.int64(j)}
    if result.warp is not None:
        arrays["warp"] = result.warp
        arrays["warp_certainty"] = result.warp_certainty
    return arrays


def write_pair(path: Path, result: MatchResult, i: int, j: int) -> None:
    from ..io import write_npz

    write_npz(path, pair_arrays(result, i, j))


def read_pair(path: Path) -> tuple[MatchResult, int, int]:
    """(matches, i, j) from one pair's NPZ; DshgsError naming the file when keys lack."""
    from ..artifacts import check_pair_arrays
    from ..io import read_npz

    z = read_npz(path)
    i, j = check_pair_arrays(z, path)
    res = MatchResult(z["ptsA"], z["ptsB"], z["certainty"], z.get("warp"),
                      z.get("warp_certainty"))
    return res, i, j
