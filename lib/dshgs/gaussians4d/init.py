"""Where the 4D Gaussians start: only where something moves.

`points_from_masks` (hybrid mode): in every frame whose dynamic mask is not empty, pixels
are drawn inside the mask (a number proportional to the mask's area, capped by
`points_per_frame`) and back-projected along their rays, at time = that frame's time, so
the times spread exactly over the frames in which the objects are seen.

The depth along the ray: the static model's expected depth at a masked pixel is the
background *behind* the object, so it is only an upper bound. Moving objects in casual
video stand on, or in front of, what surrounds them, so each connected component of the
mask takes the `ring_percentile`-th percentile of the static depth in a ring of `ring_px`
pixels around it (the nearest surroundings, e.g. the ground at the object's foot), never
beyond `behind_fraction` x the static depth at the pixel itself. Where the static render
has no depth (alpha < 0.5), the median static depth of the frame is used, and without a
static model (all4d) the `fallback_depth`.

`points_from_sfm` (all4d mode, plain 4DGS): the SfM points, each at a random time
(4DGS draws times uniformly over the clip).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch


@dataclass
class MaskInitConfig:
    points_per_frame: int = 300   # at most this many samples per frame
    pixels_per_point: float = 2.0  # one sample per this many masked pixels (fewer if capped)
    ring_px: int = 3
    ring_percentile: float = 20.0
    behind_fraction: float = 0.98
    fallback_depth: float = 1.0


def _backproject(u: np.ndarray, v: np.ndarray, z: np.ndarray, viewmat: np.ndarray,
                 K: np.ndarray) -> np.ndarray:
    """World points [M,3] of pixel coordinates (u, v) (COLMAP: centre = index + 0.5) at
    camera depth z, for a world_to_camera viewmat [4,4]."""
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    T = np.linalg.inv(viewmat)
    return cam @ T[:3, :3].T + T[:3, 3]


def points_from_masks(masks: list[np.ndarray], static_depth: list[np.ndarray | None],
                      images: list[np.ndarray], viewmats: np.ndarray, K: np.ndarray,
                      times: np.ndarray, cfg: MaskInitConfig, seed: int = 0) -> dict:
    """Samples under the dynamic masks.

    masks: bool [H,W] per frame; static_depth: expected camera depth [H,W] (0 = none) per
    frame or None; images: float [H,W,3] in [0,1]; viewmats [F,4,4]; K [3,3] (for H x W);
    times [F] normalised. Returns {"xyz" [M,3], "t" [M], "rgb" [M,3], "depth" [M],
    "spacing" [M] (world distance between neighbouring samples: the initial scale),
    "frame" [M]} as numpy arrays (M may be 0).
    """
    rng = np.random.default_rng(seed)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.ring_px + 1, 2 * cfg.ring_px + 1))
    out = {k: [] for k in ("xyz", "t", "rgb", "depth", "spacing", "frame", "component")}
    n_components = 0
    f_mean = 0.5 * (K[0, 0] + K[1, 1])
    for i, mask in enumerate(masks):
        area = int(mask.sum())
        if area == 0:
            continue
        n = int(min(cfg.points_per_frame, max(1, round(area / cfg.pixels_per_point)), area))
        depth = static_depth[i]
        have = depth is not None and bool((depth > 0).any())
        frame_median = float(np.median(depth[depth > 0])) if have else cfg.fallback_depth
        n_comp, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
        rows, cols = np.nonzero(mask)
        pick = rng.choice(area, size=n, replace=False)
        rows, cols = rows[pick], cols[pick]
        comp_depth = np.full(n_comp, frame_median)
        if have:
            for c in range(1, n_comp):
                comp = (labels == c).astype(np.uint8)
                ring = (cv2.dilate(comp, kernel) > 0) & ~mask & (depth > 0)
                if ring.any():
                    comp_depth[c] = float(np.percentile(depth[ring], cfg.ring_percentile))
        z = comp_depth[labels[rows, cols]]
        if have:
            behind = depth[rows, cols]
            z = np.where(behind > 0, np.minimum(z, cfg.behind_fraction * behind), z)
        u, v = cols + rng.random(n), rows + rng.random(n)  # anywhere inside the pixel
        out["xyz"].append(_backproject(u, v, z, np.asarray(viewmats[i], np.float64), K))
        out["t"].append(np.full(n, float(times[i])))
        out["rgb"].append(images[i][rows, cols])
        out["depth"].append(z)
        out["spacing"].append(z / f_mean * np.sqrt(area / n))
        out["frame"].append(np.full(n, i))
        out["component"].append(n_components + labels[rows, cols] - 1)
        n_components += n_comp - 1
    if not out["xyz"]:
        return {"xyz": np.zeros((0, 3)), "t": np.zeros(0), "rgb": np.zeros((0, 3)),
                "depth": np.zeros(0), "spacing": np.zeros(0), "frame": np.zeros(0, np.int64),
                "component": np.zeros(0, np.int64)}
    return {k: np.concatenate(v) for k, v in out.items()}


def component_velocities(pts: dict, times: np.ndarray, max_gap: int = 2) -> np.ndarray:
    """A velocity [M,3] (world units per unit of normalised time) for every sample: that of
    its mask component, from the 3D centroids of the components in nearby frames.

    Each component (connected part of one frame's mask) is matched to the nearest
    component centroid in the closest earlier and later frame with samples (at most
    `max_gap` frames away, and nearer than twice the component's own spread plus the
    other's); the velocity is the central (or one-sided) difference of the centroids.
    A component with no match gets 0: it is then left to the optimiser."""
    comp = pts["component"]
    m = len(comp)
    if m == 0:
        return np.zeros((0, 3))
    ids = np.unique(comp)
    cen = {c: pts["xyz"][comp == c].mean(0) for c in ids}
    spread = {c: float(np.linalg.norm(pts["xyz"][comp == c].std(0))) for c in ids}
    frame_of = {c: int(pts["frame"][comp == c][0]) for c in ids}
    by_frame: dict[int, list] = {}
    for c in ids:
        by_frame.setdefault(frame_of[c], []).append(c)
    frames = sorted(by_frame)

    def match(c, f):
        best, dist = None, np.inf
        for o in by_frame.get(f, []):
            d = float(np.linalg.norm(cen[o] - cen[c]))
            if d < dist:
                best, dist = o, d
        ok = best is not None and dist <= 2.0 * (spread[c] + spread[best])
        return best if ok else None

    vel = {}
    for c in ids:
        f = frame_of[c]
        k = frames.index(f)
        prev = next((match(c, g) for g in frames[max(0, k - 1):k][::-1] if f - g <= max_gap), None)
        nxt = next((match(c, g) for g in frames[k + 1:k + 2] if g - f <= max_gap), None)
        a = prev if prev is not None else c
        b = nxt if nxt is not None else c
        dt = float(times[frame_of[b]] - times[frame_of[a]])
        vel[c] = (cen[b] - cen[a]) / dt if dt > 0 else np.zeros(3)
    return np.stack([vel[c] for c in comp])


def knn_spacing(xyz: np.ndarray, k: int = 3) -> np.ndarray:
    """3DGS's initial scale [M] float32: sqrt of the mean squared distance to the k nearest
    other points, by the k-d tree of gaussians.model.knn_mean_distance (O(M log M); the
    all-pairs distance blocks this replaced were O(M^2)); 0.01 for fewer than two points."""
    from ..gaussians.model import knn_mean_distance

    x = np.asarray(xyz, np.float64).reshape(-1, 3)
    if len(x) <= 1:
        return np.full(len(x), 0.01, np.float32)
    return knn_mean_distance(torch.from_numpy(x), k=k).numpy().astype(np.float32)


def points_from_sfm(xyz: np.ndarray, rgb: np.ndarray, seed: int = 0) -> dict:
    """SfM points [M,3], colours uint8 [M,3] -> {"xyz", "t" (uniform in [0,1]), "rgb"
    float [0,1], "spacing" (kNN)}."""
    rng = np.random.default_rng(seed)
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    return {"xyz": xyz, "t": rng.random(len(xyz)),
            "rgb": np.asarray(rgb, np.float64).reshape(-1, 3) / 255.0,
            "spacing": knn_spacing(xyz).astype(np.float64)}
