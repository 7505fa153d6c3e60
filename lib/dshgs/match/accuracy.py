"""Scoring matches against ground truth (depth + poses, or poses alone). Used by the tests
and bench/bench_match.py; the pipeline never calls this."""
from __future__ import annotations

import numpy as np

from ..geometry import epipolar


def reproject(ptsA: np.ndarray, depthA: np.ndarray, K: np.ndarray, world_to_camera_a: np.ndarray,
              world_to_camera_b: np.ndarray, K_b: np.ndarray | None = None,
              max_depth_step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Where each A point lands in B through A's depth.

    ptsA [N,2] COLMAP pixels; depthA [H,W] metric z-depth at pixel centres; K [3,3] (COLMAP
    convention); world_to_camera_* [4,4]. Depth is bilinear between the four nearest pixel
    centres; a point whose depths (of the neighbours it takes weight from) differ by more
    than `max_depth_step` (relative) sits on a depth edge, where interpolation is
    meaningless, and is marked invalid, as are points outside the image or behind camera
    B. A point at a pixel centre reads that pixel's depth and is always valid.
    Returns (ptsB_true [N,2] float64, valid [N] bool)."""
    a = np.asarray(ptsA, np.float64)
    H, W = depthA.shape
    x, y = a[:, 0] - 0.5, a[:, 1] - 0.5                    # COLMAP -> pixel index
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < W) & (y0 + 1 < H)
    # clamp only to index safely; `inside` already says which are valid
    x0c, y0c = np.clip(x0, 0, W - 2), np.clip(y0, 0, H - 2)
    d = np.stack([depthA[y0c, x0c], depthA[y0c, x0c + 1], depthA[y0c + 1, x0c],
                  depthA[y0c + 1, x0c + 1]], 1).astype(np.float64)
    fx, fy = x - x0c, y - y0c
    wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    z = np.sum(wts * d, axis=1)
    # only the neighbours that carry weight count (a point at a pixel centre is exact)
    used = wts > 1e-3
    hi = np.where(used, d, -np.inf).max(1)
    lo = np.where(used, d, np.inf).min(1)
    smooth = (hi - lo) <= max_depth_step * np.maximum(lo, 1e-12)
    rays = np.c_[a, np.ones(len(a))] @ np.linalg.inv(np.asarray(K, np.float64)).T
    R, t = epipolar.relative_motion(world_to_camera_a, world_to_camera_b)
    Xb = (rays * z[:, None]) @ R.T + t
    Kb = np.asarray(K if K_b is None else K_b, np.float64)
    p = Xb @ Kb.T
    front = p[:, 2] > 1e-9
    out = p[:, :2] / np.where(front, p[:, 2], 1.0)[:, None]
    valid = inside & smooth & front & np.isfinite(z) & (z > 0)
    return out, valid


def points_in_mask(pts: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """[N] bool: the pixel under each COLMAP point is set in mask [H,W] (outside = False)."""
    H, W = mask.shape
    c = np.floor(pts[:, 0]).astype(int)
    r = np.floor(pts[:, 1]).astype(int)
    ok = (c >= 0) & (c < W) & (r >= 0) & (r < H)
    out = np.zeros(len(pts), bool)
    out[ok] = mask[r[ok], c[ok]] > 0
    return out


def pose_errors(ptsA: np.ndarray, ptsB: np.ndarray, K: np.ndarray, world_to_camera_a,
                world_to_camera_b, threshold_px: float = 1.0, method: str = "magsac") -> dict:
    """Relative pose from the matches (essential matrix + cheirality) against ground truth.

    Returns {"rot_err_deg", "t_err_deg", "gt_rot_deg" (how much the camera really turned),
    "inliers", "inlier_ratio"}; errors are None when no E was found."""
    E, inl = epipolar.estimate_essential(ptsA, ptsB, K, threshold_px, method)
    R_gt, t_gt = epipolar.relative_motion(world_to_camera_a, world_to_camera_b)
    out = {"gt_rot_deg": epipolar.rotation_error_deg(np.eye(3), R_gt),
           "inliers": int(inl.sum()), "inlier_ratio": float(inl.mean()) if len(inl) else 0.0,
           "rot_err_deg": None, "t_err_deg": None}
    if E is None:
        return out
    R, t, _ = epipolar.relative_pose(E, ptsA, ptsB, K, inl)
    out["rot_err_deg"] = epipolar.rotation_error_deg(R, R_gt)
    out["t_err_deg"] = epipolar.direction_error_deg(t, t_gt)
    return out


def kitti_world_to_camera(poses_txt_line: np.ndarray) -> np.ndarray:
    """One line of KITTI odometry poses (12 numbers: 3x4 camera-to-world, row-major) ->
    world_to_camera [4,4]."""
    T = np.eye(4)
    T[:3] = np.asarray(poses_txt_line, np.float64).reshape(3, 4)
    return np.linalg.inv(T)


def kitti_K(fx: float = 707.0912, fy: float = 707.0912, cx: float = 601.8873,
            cy: float = 183.1104) -> np.ndarray:
    """KITTI's K (sequence 06 by default) converted to the COLMAP convention: KITTI's
    principal point is in pixel-index units (OpenCV calibration, centre of pixel 0 = 0),
    so cx, cy gain 0.5."""
    return np.array([[fx, 0.0, cx + 0.5], [0.0, fy, cy + 0.5], [0.0, 0.0, 1.0]])


__all__ = ["reproject", "points_in_mask", "pose_errors", "kitti_world_to_camera", "kitti_K"]
