"""Re-draw each frame's dynamic mask along colour edges (GrabCut), keeping the decision.

The classifier decides *which* regions move, from the geometry of their matches; its masks
are unions of stage-01 instances and superpixels, whose edges leak into the background (a
dog merged with the grass it stands on) or stop inside the object (half a camel). GrabCut
(Rother et al. 2004: colour GMMs + graph cut, OpenCV) redraws the outline inside a narrow
band around the mask: the mask's core (eroded by `sure_px`) stays dynamic, everything
farther than `band_px` stays static, only the band between is decided by colour. So the
refinement can move an edge by at most ~`band_px` but can never create or delete a mover.

    refined = grabcut_refine(mask, image, sure_px=8, band_px=10)
"""
from __future__ import annotations

import cv2
import numpy as np


def _square(radius: int) -> np.ndarray:
    return np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)


def grabcut_refine(mask: np.ndarray, image: np.ndarray, *, sure_px: int, band_px: int,
                   iters: int = 3, min_px: int = 64) -> np.ndarray:
    """bool [H,W] `mask` redrawn by GrabCut on uint8 RGB `image` [H,W,3] (same size).

    sure_px: the mask eroded by this radius is certainly dynamic (0 = none is certain).
    band_px: pixels farther than this from the mask are certainly static.
    Masks under `min_px` pixels, masks with no certainly-static pixel left, and frames where
    GrabCut fails (a colour model that cannot be fitted) come back unchanged."""
    mask = np.asarray(mask, bool)
    if mask.sum() < min_px or band_px <= 0:
        return mask
    m8 = mask.astype(np.uint8)
    trimap = np.full(mask.shape, cv2.GC_PR_BGD, np.uint8)
    trimap[mask] = cv2.GC_PR_FGD
    if sure_px > 0:
        trimap[cv2.erode(m8, _square(sure_px)) > 0] = cv2.GC_FGD
    far = cv2.dilate(m8, _square(band_px)) == 0
    if far.sum() < min_px:
        return mask
    trimap[far] = cv2.GC_BGD
    bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
    cv2.setRNGSeed(0)  # GrabCut's k-means start: same input, same mask
    bgr = np.ascontiguousarray(np.asarray(image, np.uint8)[..., 2::-1])
    try:
        cv2.grabCut(bgr, trimap, None, bgd, fgd, int(iters), cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return mask
    return (trimap == cv2.GC_FGD) | (trimap == cv2.GC_PR_FGD)
