"""Intrinsics when a source has none."""
from __future__ import annotations

import numpy as np

FOCAL_FACTOR = 1.2  # COLMAP's default prior: focal = 1.2 x the longer side


def guess_K(width: int, height: int, focal_factor: float = FOCAL_FACTOR) -> np.ndarray:
    """K [3,3] float64 for unknown intrinsics: focal = focal_factor x max(W, H), principal
    point at the image centre (COLMAP convention: (W/2, H/2))."""
    f = focal_factor * max(width, height)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
