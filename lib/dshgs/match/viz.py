"""A picture of one pair's matches, for the report."""
from __future__ import annotations

import cv2
import numpy as np

from .base import MatchResult, to_uint8_rgb


def draw_matches(imageA: np.ndarray, imageB: np.ndarray, result: MatchResult,
                 max_lines: int = 80, max_dots: int = 2000, inliers: np.ndarray | None = None,
                 min_width: int = 640, seed: int = 0) -> np.ndarray:
    """uint8 RGB picture: A above B (side by side for portrait frames), both enlarged to at
    least `min_width` wide, dimmed; up to `max_dots` matches as dots on A and B and
    `max_lines` of them joined by lines. Colour: green -> red with falling certainty or,
    when `inliers` [N] bool is given, green = inlier, red = outlier."""
    a, b = to_uint8_rgb(imageA), to_uint8_rgb(imageB)
    s = max(1.0, min_width / max(a.shape[1], b.shape[1]))
    if s > 1.0:
        a = cv2.resize(a, None, fx=s, fy=s, interpolation=cv2.INTER_LINEAR)
        b = cv2.resize(b, None, fx=s, fy=s, interpolation=cv2.INTER_LINEAR)
    stacked = a.shape[1] >= a.shape[0]  # landscape: one above the other keeps lines short
    if stacked:
        off = np.array([0.0, a.shape[0]])
        canvas = np.zeros((a.shape[0] + b.shape[0], max(a.shape[1], b.shape[1]), 3), np.uint8)
        canvas[: a.shape[0], : a.shape[1]] = a
        canvas[a.shape[0]:, : b.shape[1]] = b
    else:
        off = np.array([a.shape[1], 0.0])
        canvas = np.zeros((max(a.shape[0], b.shape[0]), a.shape[1] + b.shape[1], 3), np.uint8)
        canvas[: a.shape[0], : a.shape[1]] = a
        canvas[: b.shape[0], a.shape[1]:] = b
    canvas = (canvas * 0.6).astype(np.uint8)  # dim, so that the marks stand out
    n = len(result)
    if n == 0:
        return canvas
    good = result.certainty if inliers is None else np.asarray(inliers, np.float32)
    colours = np.stack([255 * (1 - good), 255 * good, np.full(n, 60.0)], 1).astype(int)
    rng = np.random.default_rng(seed)
    # COLMAP pixels -> drawing coordinates of the enlarged canvas (pixel index units)
    pa = result.ptsA * s - 0.5
    pb = result.ptsB * s - 0.5 + off
    for k in rng.permutation(n)[:max_dots]:
        col = tuple(map(int, colours[k]))
        cv2.circle(canvas, tuple(np.round(pa[k]).astype(int)), 1, col, -1)
        cv2.circle(canvas, tuple(np.round(pb[k]).astype(int)), 1, col, -1)
    for k in rng.permutation(n)[:max_lines]:
        cv2.line(canvas, tuple(np.round(pa[k]).astype(int)), tuple(np.round(pb[k]).astype(int)),
                 tuple(map(int, colours[k])), 1, cv2.LINE_AA)
    return canvas
