"""The contact cue of the multi-view motion test (motion-notes.md): traffic coming towards a
forward-moving camera is explained exactly by a static point at a fraction k < 1 of its
depth, in any number of frames, so reprojection, cheirality and depth order all pass. Its
static reading is pulled towards the camera: the part of the region that meets the ground
in the image floats above the ground in 3D (a point at height h reads as hc + k (h - hc),
hc the camera's height: a wheel at h = 0 floats at (1 - k) hc).

    ground = fit_ground_plane(points, centres, ups)          # None without a clear ground
    ground = ground_under_cameras(points, poses)              # ... the cameras' {frame: world_to_camera}
    band = contact_band(id_map, ground_ids, gap_px)           # pixels just above the ground
    below = contact_below(id_map, band)                       # each pixel's contact row, -1
    flat = flat_ground_map(px, on_plane, shape, cell)         # ground instance on the plane

The ground is the largest plane of the static SfM points (RANSAC) that every camera sees
from above, its normal within 30 degrees of the cameras' mean up direction; hc is the
cameras' median height over it. A region's observation is at its contact when the pixel
`gap` below it belongs to a ground region (an instance whose own tracks triangulate mostly
onto the plane). A track need not lie in that band: each observation is carried down its
image column, inside its region, to the contact, at its own depth in that camera. That is
exact for a face square to the view; for one that recedes downwards (a box's top, a slope)
the contact is nearer than the carried depth, so the reading lies lower: carrying can only
understate a float. On the synth street scene with one instance per object, the band
alone judged 2 of the oncoming car's 142 tracks; carried, 51 are judged and 36 float.
The contact is trusted only where the ground instance below it is ground in 3D (2 or more
of its tracks near that pixel, at least half of them on the plane): on the synth `still` scene stage 01's classical
instances give the foot of a side wall to the floor's instance, and that wall's carried
reading, 0.8 m up the wall, read as a float on 43 tracks without this check, none with it.

A static object standing on the ground meets it at a height near 0 (a car's sill at ~0.15
hc), but stage 01's instances blur where: on the synth `parallel` scene (the pipeline's own
SfM) the floor's classical instance takes the foot of the right-hand wall, and the wall's
contact reads up to 0.45 hc (at 0.35 hc 84 of its 171 judged tracks failed; at 0.42, 11; at
0.5, none). `verify_contact_float` (0.5 hc) sits above that and below what oncoming traffic
reads as: its lower edge reads (1 - k) hc with k = v_cam / (v_cam + v_car), over 0.5 hc when
the car drives faster than the camera (the street scene's oncoming car: 0.57 hc, 36 of its
51 judged tracks over 0.5 hc even at verify_z sigmas farther).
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


def ground_under_cameras(points: np.ndarray, poses: dict[int, np.ndarray],
                         seed: int = 0) -> GroundPlane | None:
    """fit_ground_plane for the cameras of `poses` {frame: world_to_camera [4,4]}: their
    centres and up directions (image y points down: the up is -R^T e_y)."""
    if len(poses) < 2:
        return None
    Rs = np.stack([poses[f][:3, :3] for f in sorted(poses)])
    ts = np.stack([poses[f][:3, 3] for f in sorted(poses)])
    centres = -np.einsum("cji,cj->ci", Rs, ts)
    return fit_ground_plane(points, centres, -Rs[:, 1, :], seed=seed)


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


def contact_below(id_map: np.ndarray, band: np.ndarray) -> np.ndarray:
    """int [h,w]: for each pixel, the row of the first `band` pixel at or below it in its
    column that is reached without leaving its region (-1: none). A region's reading is
    carried down to where it meets the ground: a track need not lie in the band itself."""
    idm = np.asarray(id_map).astype(np.int64)
    h, _ = idm.shape
    out = np.full(idm.shape, -1, np.int64)
    out[h - 1] = np.where(band[h - 1], h - 1, -1)
    for r in range(h - 2, -1, -1):
        out[r] = np.where(band[r], r, np.where(idm[r] == idm[r + 1], out[r + 1], -1))
    return out


def flat_ground_map(px: np.ndarray, on_plane: np.ndarray, shape: tuple[int, int], cell: int,
                    min_tracks: int = 2, share: float = 0.5) -> np.ndarray:
    """bool [h,w]: where at least `min_tracks` of the ground regions' observations `px`
    [M,2] (x, y at the map's size) lie within the 3 x 3 cells of `cell` pixels around a
    pixel and at least `share` of them on the plane (`on_plane` [M]): where the ground
    instance is ground in 3D, not the foot of a wall that stage 01 gave to the floor."""
    h, w = shape
    cell = max(1, int(cell))
    gh, gw = h // cell + 1, w // cell + 1
    tot = np.zeros((gh + 2, gw + 2))
    onp = np.zeros((gh + 2, gw + 2))
    if len(px):
        cx = np.clip(np.floor(px[:, 0] / cell).astype(int), 0, gw - 1) + 1
        cy = np.clip(np.floor(px[:, 1] / cell).astype(int), 0, gh - 1) + 1
        np.add.at(tot, (cy, cx), 1.0)
        np.add.at(onp, (cy, cx), on_plane.astype(np.float64))

    def box3(a):
        return sum(a[1 + dy:gh + 1 + dy, 1 + dx:gw + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1))

    t3, o3 = box3(tot), box3(onp)
    ok = (t3 >= min_tracks) & (o3 >= share * t3)
    rows = np.minimum(np.arange(h) // cell, gh - 1)
    cols = np.minimum(np.arange(w) // cell, gw - 1)
    return ok[rows[:, None], cols[None, :]]
