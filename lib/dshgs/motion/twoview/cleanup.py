"""Cleaning of the per-frame dynamic masks: fill small holes, drop thin slivers and specks,
then (optionally) grow the mask so that SfM and the static stage never see a moving pixel."""
from __future__ import annotations

import cv2
import numpy as np


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def clean_mask(mask: np.ndarray, *, hole_px: int = 0, speck_px: int = 0, sliver_px: int = 0,
               dilate_px: int = 0) -> np.ndarray:
    """bool [H,W] -> bool [H,W].

    hole_px:   fill background components (not touching the border) smaller than this area.
    speck_px:  remove foreground components smaller than this area.
    sliver_px: remove parts thinner than 2 * sliver_px + 1 pixels (a morphological opening
               with a disk of that radius; what survives is kept at its original shape where
               it overlaps the opening).
    dilate_px: grow the result by a disk of this radius.
    """
    m = mask.astype(np.uint8)
    if sliver_px > 0 and m.any():
        opened = cv2.morphologyEx(m, cv2.MORPH_OPEN, _disk(sliver_px))
        # keep the original outline of parts that are not slivers: reconstruct by a small
        # dilation of the opening, limited to the original mask
        m = (cv2.dilate(opened, _disk(sliver_px)) & m).astype(np.uint8)
    if speck_px > 0 and m.any():
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        keep = stats[:, cv2.CC_STAT_AREA] >= speck_px
        keep[0] = False
        m = keep[lab].astype(np.uint8)
    if hole_px > 0 and m.any():
        inv = (1 - m).astype(np.uint8)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
        h, w = m.shape
        border = set(np.unique(lab[0])) | set(np.unique(lab[-1])) | \
            set(np.unique(lab[:, 0])) | set(np.unique(lab[:, -1]))
        fill = stats[:, cv2.CC_STAT_AREA] < hole_px
        for k in border:
            fill[k] = False
        fill[0] = False  # label 0 of the inverse is the mask itself
        m = (m.astype(bool) | (fill[lab] & inv.astype(bool))).astype(np.uint8)
    if dilate_px > 0 and m.any():
        m = cv2.dilate(m, _disk(dilate_px))
    return m.astype(bool)
