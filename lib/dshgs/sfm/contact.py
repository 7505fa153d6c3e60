"""The contact cue of the multi-view motion test (motion-notes.md): traffic coming towards a
forward-moving camera is explained exactly by a static point at a fraction k < 1 of its
depth, in any number of frames, so reprojection, cheirality and depth order all pass. Its
static reading is pulled towards the camera: the part of the region that meets the ground
in the image floats above the ground in 3D (a point at height h reads as hc + k (h - hc),
hc the camera's height: a wheel at h = 0 floats at (1 - k) hc).

    ground = fit_ground_plane(points, centres, ups)          # None without a clear ground
    band = contact_band(id_map, ground_ids, gap_px)           # pixels just above the ground

The ground is the largest plane of the static SfM points (RANSAC) that every camera sees
from above, its normal within 30 degrees of the cameras' mean up direction; hc is the
cameras' median height over it. A region's observation is at its contact when the pixel
`gap` below it belongs to a ground region (an instance whose own tracks triangulate mostly
onto the plane). A static object standing on the ground meets it at a height near 0 (a car's sill
at ~0.15 hc); `verify_contact_float` (0.5 hc) is far above that and below what oncoming
traffic reads as (k <= 0.5 when it drives at the camera's speed or faster).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_TILT_DEG = 30.0      # the ground's normal against the cameras' up direction
RANSAC_ITERS = 300
MIN_INLIER_SHARE = 0.15  # of the static points: a ground the scene actually shows
GROUND_REGION_SHARE = 0.5


@dataclass
class GroundPlane:
    """n . X + d = height above the ground (n unit, cameras on the positive side)."""

    normal: np.ndarray
    offset: float
    camera_height: float
    inliers: np.ndarray      # [M] bool over the points it was fitted to
    threshold: float

    def height(self, X: np.ndarray) -> np.ndarray:
        return X @ self.normal + self.offset

    def to_json(self) -> dict:
        return {"normal": [round(float(v), 6) for v in self.normal], "offset": round(float(self.offset), 6),
                "camera_height": round(float(self.camera_height), 6), "inliers": int(self.inliers.sum()),
                "threshold": round(float(self.threshold), 6)}


def fit_ground_plane(points: np.ndarray, centres: np.ndarray, ups: np.ndarray,
                     seed: int = 0) -> GroundPlane | None:
    """The ground of the static points [M,3] seen by cameras at `centres` [C,3] whose up
    directions (world) are `ups` [C,3]; None when no plane qualifies."""
    pts = np.asarray(points, np.float64)
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) < 50 or len(centres) < 2:
        return None
    up = ups.mean(0)
    up /= max(np.linalg.norm(up), 1e-12)
    scale = float(np.median(np.linalg.norm(pts - np.median(centres, 0), axis=1)))
    thr = 0.01 * scale
    rng = np.random.default_rng(seed)
    best, best_n = None, 0
    cos_tilt = np.cos(np.radians(MAX_TILT_DEG))
    for _ in range(RANSAC_ITERS):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n /= np.linalg.norm(n)
        if n @ up < 0:
            n = -n
        if n @ up < cos_tilt:
            continue
        d = -float(n @ a)
        if np.any(centres @ n + d <= 0):   # every camera above it
            continue
        inl = np.abs(pts @ n + d) < thr
        if inl.sum() > best_n:
            best, best_n = (n, d), int(inl.sum())
    if best is None or best_n < max(50, MIN_INLIER_SHARE * len(pts)):
        return None
    n, d = best
    inl = np.abs(pts @ n + d) < thr
    # least squares on the inliers: the normal is the smallest singular vector
    q = pts[inl]
    mu = q.mean(0)
    n2 = np.linalg.svd(q - mu)[2][-1]
    n2 = n2 if n2 @ n > 0 else -n2
    d2 = -float(n2 @ mu)
    hc = float(np.median(centres @ n2 + d2))
    if hc <= 0:
        return None
    inl = np.abs(pts @ n2 + d2) < thr
    return GroundPlane(n2, d2, hc, inl, thr)


def ground_regions(point_region: np.ndarray, on_ground: np.ndarray, min_points: int = 5) -> set[int]:
    """Instances (`point_region`, 0 = none) whose points or tracks are mostly on the plane."""
    out = set()
    for k in np.unique(point_region):
        if k <= 0:
            continue
        s = point_region == k
        if s.sum() >= min_points and on_ground[s].mean() >= GROUND_REGION_SHARE:
            out.add(int(k))
    return out


def contact_band(id_map: np.ndarray, ground_ids: np.ndarray, gap: int) -> np.ndarray:
    """bool [h,w]: pixels of a non-ground region whose pixel `gap` rows below belongs to a
    ground region (`ground_ids`, an int array): the band along the region's lower boundary
    where it meets the ground."""
    idm = np.asarray(id_map).astype(np.int64)
    below = np.full_like(idm, -1)
    if gap < idm.shape[0]:
        below[:-gap] = idm[gap:]
    return np.isin(below, ground_ids) & ~np.isin(idm, ground_ids) & (idm > 0)
