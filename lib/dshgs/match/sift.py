"""Sparse classical matcher: SIFT (RootSIFT descriptors) with Lowe's ratio test and a
mutual-nearest-neighbour check. No weights.

Good at: sub-pixel accurate, scale- and rotation-invariant matches, also across wide
baselines; its outliers are few. Bad at: it is sparse, and it gives nothing where there is
no texture (sky, road, walls) or little (a small object far away), so a static region
without texture and a moving object look alike to a density criterion.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .base import MatchResult, PairMatcher, resize_max_side, to_gray, to_uint8_rgb


@dataclass
class SiftMatcher(PairMatcher):
    """max_side:    images are downscaled so that max(H, W) <= max_side (0 = full size).
    ratio:       Lowe's ratio test: keep a match when d1 / d2 < ratio.
    num_matches: keep at most this many (the most certain first); 0 = all.
    nfeatures:   SIFT keypoints per image (0 = OpenCV's unlimited).
    certainty of a match = 1 - d1/d2 (0 for an ambiguous one, 1 for a unique one)."""

    max_side: int = 1024
    ratio: float = 0.8
    num_matches: int = 5000
    nfeatures: int = 8000
    name: str = "sift"
    dense: bool = False

    def __post_init__(self):
        # enable_precise_upscale: without it OpenCV's first (2x upsampled) octave shifts every
        # keypoint by +0.25 px (measured on Gaussian blobs), a bias that does not cancel
        # under zoom.
        self._sift = cv2.SIFT_create(nfeatures=int(self.nfeatures), enable_precise_upscale=True)

    def features(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(keypoints [K,2] float64 COLMAP pixels at full resolution, RootSIFT [K,128])."""
        small, (sx, sy) = resize_max_side(to_uint8_rgb(image), self.max_side)
        kps, desc = self._sift.detectAndCompute(to_gray(small), None)
        if desc is None or len(kps) == 0:
            return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
        xy = np.array([k.pt for k in kps], dtype=np.float64) + 0.5  # OpenCV index -> COLMAP
        xy /= np.array([sx, sy])
        # RootSIFT (Arandjelovic & Zisserman 2012): Hellinger kernel, better NN matching.
        desc = desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
        return xy, np.sqrt(desc).astype(np.float32)

    def match_features(self, fa, fb) -> MatchResult:
        (xa, da), (xb, db) = fa, fb
        if len(da) < 2 or len(db) < 2:
            return MatchResult(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        bf = cv2.BFMatcher(cv2.NORM_L2)
        ab = bf.knnMatch(da, db, k=2)
        ba = bf.knnMatch(db, da, k=1)
        best_ba = np.array([m[0].trainIdx if m else -1 for m in ba])
        ia, ib, cert = [], [], []
        for m in ab:
            if len(m) < 2:
                continue
            r = m[0].distance / max(m[1].distance, 1e-12)
            if r < self.ratio and best_ba[m[0].trainIdx] == m[0].queryIdx:
                ia.append(m[0].queryIdx)
                ib.append(m[0].trainIdx)
                cert.append(1.0 - r)
        ia, ib, cert = np.array(ia, int), np.array(ib, int), np.array(cert)
        if self.num_matches > 0 and len(cert) > self.num_matches:
            keep = np.argsort(-cert, kind="stable")[: self.num_matches]
            ia, ib, cert = ia[keep], ib[keep], cert[keep]
        return MatchResult(xa[ia], xb[ib], cert)

    def match(self, imageA: np.ndarray, imageB: np.ndarray, seed: int | None = None
              ) -> MatchResult:
        """Deterministic; `seed` is accepted for the common interface and unused."""
        return self.match_features(self.features(imageA), self.features(imageB))
