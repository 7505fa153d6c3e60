"""The scene transform the Gaussian stages use: x_norm = (x - center) * scale.

It puts every camera centre and all but the farthest few per cent of the points inside
the unit sphere. The farthest points are left out of the bound because SfM always
leaves a few far-off (often wrong) points that would otherwise shrink the scene.
"""
from __future__ import annotations

import numpy as np

# Points beyond this percentile of their distance to the points' median do not set the bound.
POINT_PERCENTILE = 97.0


def scene_normalization(camera_centers: np.ndarray, points: np.ndarray) -> dict:
    """{"center": [3], "scale": float} for camera centres [N,3] and points [M,3] (world units).

    center is the middle of the bounding box of the centres and the kept points; scale is
    1 / the largest distance from it (1.0 when everything coincides).
    """
    C = np.asarray(camera_centers, np.float64).reshape(-1, 3)
    P = np.asarray(points, np.float64).reshape(-1, 3)
    P = P[np.all(np.isfinite(P), axis=1)]
    if len(P):
        d = np.linalg.norm(P - np.median(P, axis=0), axis=1)
        P = P[d <= np.percentile(d, POINT_PERCENTILE)]
    S = np.concatenate([C, P])
    if len(S) == 0:
        return {"center": [0.0, 0.0, 0.0], "scale": 1.0}
    center = 0.5 * (S.min(axis=0) + S.max(axis=0))
    radius = float(np.linalg.norm(S - center, axis=1).max())
    scale = 1.0 / radius if radius > 1e-12 else 1.0
    return {"center": [float(x) for x in center], "scale": scale}
