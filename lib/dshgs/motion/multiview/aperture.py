"""How well a match is measured in each direction: the aperture problem, for the motion test.

A dense matcher pins a point down only across the image structure under it. On a straight
edge or a stripe texture the match may slide along the stripes by pixels while staying exact
across them, so a static stripe-textured wall's tracks failed the reprojection test (synth
`parallax`: its pink wall was called dynamic, 1.2 % of the frame). The structure tensor
of the image around the point says which directions were measured:

    S = G_sigma * [[Ix^2, Ix Iy], [Ix Iy, Iy^2]],   W ~ e1 e1^T + q e2 e2^T,  q = lambda_min / lambda_max

e1 across the structure, e2 along it; q is 1 at a corner or a blob (W = I: nothing changes
there), floored at `floor` so that a track seen only on parallel stripes still has a
well-posed triangulation. W is scaled to trace 2 (x 2 / (1 + q)): under isotropic matcher
noise sigma, r^T W r then has the same expectation 2 sigma^2 at an edge as at a corner, so
one noise threshold (the reference tracks' median + k MAD) holds for both; unscaled, the
many edge tracks pulled the threshold down and the corners failed it. triangulate.py weighs
each observation's residual by W (r^T W r), for the reference tracks and for the tracks
tested alike.

    info = aperture_weights(tracks.xy, tracks.frame, gray, sigma_px)   # [N,L,2,2]
    W = weights_at(structure_tensor(gray, sigma_px), pts, trace2=False)   # [N,2,2] (stage 03)

Stage 03 judges each match's epipolar residual with these weights (pair_model.py,
geometry/epipolar.py's sampson_distance with infoA/infoB: a Mahalanobis Sampson distance),
without the trace-2 scaling: W <= I, so a residual is only ever discounted along a
direction the image did not measure, never inflated across an edge (a dense matcher is not
more precise across an edge than at a corner, and 03 must not find motion the plain
distance does not show).
"""
from __future__ import annotations

from typing import Callable

import cv2
import numpy as np


def gray_at(image: np.ndarray, W: int, H: int) -> np.ndarray:
    """A frame (RGB uint8, or already grey) in grey at W x H, the size its points are in."""
    img = np.asarray(image)
    g = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    return g if g.shape == (H, W) else cv2.resize(g, (W, H), interpolation=cv2.INTER_AREA)


def structure_tensor(gray: np.ndarray, sigma_px: float) -> np.ndarray:
    """[H,W,3] (Sxx, Sxy, Syy) of a grey image (any dtype), smoothed by a Gaussian of sigma_px."""
    g = gray.astype(np.float32)
    if g.max() > 1.5:
        g = g / 255.0
    ix = cv2.Scharr(g, cv2.CV_32F, 1, 0) / 32.0
    iy = cv2.Scharr(g, cv2.CV_32F, 0, 1) / 32.0
    comps = [ix * ix, ix * iy, iy * iy]
    return np.stack([cv2.GaussianBlur(c, (0, 0), sigma_px) for c in comps], -1)


def normalised_weight(S: np.ndarray, floor: float = 0.01, trace2: bool = True) -> np.ndarray:
    """[...,3] (Sxx, Sxy, Syy) -> [...,2,2] W = (e1 e1^T + q e2 e2^T) x 2 / (1 + q), q = the
    eigenvalue ratio, at least `floor`; the identity where the image is flat (no structure:
    no direction favoured). trace2=False leaves out the factor 2 / (1 + q): W's largest
    eigenvalue is 1, so an edge is measured across as well as a corner is, never better, and
    r^T W r never exceeds |r|^2 (stage 03: the weights only discount unmeasured directions)."""
    a, b, c = S[..., 0].astype(np.float64), S[..., 1].astype(np.float64), S[..., 2].astype(np.float64)
    half_tr = 0.5 * (a + c)
    disc = np.sqrt(np.maximum(0.25 * (a - c) ** 2 + b * b, 0.0))
    lmax, lmin = half_tr + disc, half_tr - disc
    # the eigenvector of lmax: (b, lmax - a), or the axis where b = 0
    ex, ey = b, lmax - a
    n = np.hypot(ex, ey)
    axis_x = a >= c
    ex = np.where(n > 1e-20, ex / np.maximum(n, 1e-300), np.where(axis_x, 1.0, 0.0))
    ey = np.where(n > 1e-20, ey / np.maximum(n, 1e-300), np.where(axis_x, 0.0, 1.0))
    flat = lmax <= 1e-12
    ratio = np.where(flat, 1.0, np.clip(lmin / np.maximum(lmax, 1e-300), floor, 1.0))
    # W = e1 e1^T + ratio e2 e2^T, e2 = (-ey, ex)
    W = np.empty(S.shape[:-1] + (2, 2))
    W[..., 0, 0] = ex * ex + ratio * ey * ey
    W[..., 1, 1] = ey * ey + ratio * ex * ex
    W[..., 0, 1] = W[..., 1, 0] = (1.0 - ratio) * ex * ey
    return W * (2.0 / (1.0 + ratio))[..., None, None] if trace2 else W


def aperture_weights(xy: np.ndarray, frame: np.ndarray, gray: Callable[[int], np.ndarray],
                     sigma_px: float, floor: float = 0.01) -> np.ndarray:
    """[N,L,2,2] W at every observation of tracks xy [N,L,2] (pixels of gray(f)'s size; NaN
    where absent) in frames frame [N,L] (-1 where absent); the identity where absent."""
    N, L = frame.shape
    out = np.broadcast_to(np.eye(2), (N, L, 2, 2)).copy()
    for f in np.unique(frame[frame >= 0]):
        at = frame == f
        out[at] = weights_at(structure_tensor(gray(int(f)), sigma_px), xy[at], floor)
    return out


def weights_at(S: np.ndarray, pts: np.ndarray, floor: float = 0.01, trace2: bool = True
               ) -> np.ndarray:
    """[N,2,2] W at points pts [N,2] (COLMAP pixels of S's image) from its structure tensor
    S [H,W,3] (structure_tensor); trace2 as in normalised_weight (stage 03: False)."""
    h, w = S.shape[:2]
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    col = np.clip(np.floor(pts[:, 0]).astype(np.int64), 0, w - 1)   # COLMAP: pixel centres at +0.5
    row = np.clip(np.floor(pts[:, 1]).astype(np.int64), 0, h - 1)
    return normalised_weight(S[row, col], floor, trace2)
