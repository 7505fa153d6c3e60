"""Dense classical matcher: DIS optical flow (OpenCV) both ways, forward-backward
consistency as a per-pixel certainty, then N matches drawn by certainty as RoMa's
`sample()` does. No weights.

Good at: a match candidate at every pixel, also in low-texture regions (the flow is
propagated there), with a certainty that drops at occlusions, at the image border and
where the two directions disagree; a dense warp for the classifier. Fast.
Bad at: optical flow assumes small motion and brightness constancy, so wide baselines,
large rotations and fast objects fail (certainty then drops, or worse, the flow is
smoothly wrong and consistent both ways); in textureless areas the flow is interpolated,
so a match there is a guess that happens to be consistent; matches are on a pixel lattice
of the matching resolution (accuracy ~ a fraction of a pixel at that resolution).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .base import (MatchResult, grid_centres, grid_shape, resize_max_side,
                   sample_by_certainty, to_gray, to_uint8_rgb)

PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass
class DenseFlowMatcher:
    """max_side:    images are downscaled so that max(H, W) <= max_side (0 = full size).
    num_matches: matches drawn per pair.
    fb_sigma:    certainty = exp(-e^2 / (2 sigma^2)), e = forward-backward error in pixels
                 at the matching resolution.
    sample_thresh: certainties above it count as 1 when sampling (RoMa's rule).
    preset:      DIS preset, "ultrafast" | "fast" | "medium".
    warp_side:   max side of the stored low-resolution warp grid.
    pad:         pixels of replicated border added around both images for the flow
                 (0 = none, the default; see flow_and_certainty).
    finest_scale: DIS's finest pyramid level of the patch search (0 = full resolution);
                 -1 = auto: 0 up to 640 px (on a 256x144 synthetic scene it cut matches
                 off by > 3 px from 3.0% to 1.1%), the preset's 1 above (same accuracy on
                 KITTI at 1024 px, 2.5x faster).
    seed:        seed of the sampling when `match` is given none (each call starts afresh,
                 so a pair's matches do not depend on which pairs came before)."""

    max_side: int = 1024
    num_matches: int = 5000
    fb_sigma: float = 0.25
    sample_thresh: float = 0.05
    preset: str = "medium"
    warp_side: int = 128
    pad: int = 0
    finest_scale: int = -1
    seed: int = 0
    name: str = "dense"
    dense: bool = True

    def __post_init__(self):
        if self.preset not in PRESETS:
            from ..errors import DshgsError

            raise DshgsError(f"02_roma: DIS preset {self.preset!r} is unknown; use one of "
                             f"{sorted(PRESETS)}")
        self._dis = cv2.DISOpticalFlow_create(PRESETS[self.preset])

    def flow_and_certainty(self, gray_a: np.ndarray, gray_b: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
        """Forward flow [h,w,2] (pixel index units, A -> B) and its certainty [h,w] in [0,1].

        Both images must have the same size (the matching resolution)."""
        h, w = gray_a.shape
        fs = self.finest_scale if self.finest_scale >= 0 else (0 if max(h, w) <= 640 else 1)
        self._dis.setFinestScale(int(fs))
        p = int(self.pad)
        if p > 0:
            # DIS is unreliable within ~a coarse patch of the image border (on a zoom pair:
            # 72% of the bottom rows off by > 1 px, 1% with 32 px of replicated border).
            # Off by default: on KITTI the padding made border matches certain but wrong
            # (streaks of replicated pixels), while without it the FB check drops them.
            def padded(g):
                return cv2.copyMakeBorder(g, p, p, p, p, cv2.BORDER_REPLICATE)
            fwd = self._dis.calc(padded(gray_a), padded(gray_b), None)[p:p + h, p:p + w]
            bwd = self._dis.calc(padded(gray_b), padded(gray_a), None)[p:p + h, p:p + w]
        else:
            fwd = self._dis.calc(gray_a, gray_b, None)
            bwd = self._dis.calc(gray_b, gray_a, None)
        fwd, bwd = np.ascontiguousarray(fwd), np.ascontiguousarray(bwd)
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        tx, ty = gx + fwd[..., 0], gy + fwd[..., 1]
        back = cv2.remap(bwd, tx, ty, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        err = np.linalg.norm(fwd + back, axis=-1)
        cert = np.exp(-0.5 * (err / self.fb_sigma) ** 2)
        # A target outside image B (continuous extent [-0.5, w-0.5) in index units) has no
        # match there at all, whatever the flow says.
        inside = (tx >= -0.5) & (tx < w - 0.5) & (ty >= -0.5) & (ty < h - 0.5)
        cert[~inside] = 0.0
        return fwd, cert.astype(np.float32)

    def match(self, imageA: np.ndarray, imageB: np.ndarray, seed: int | None = None
              ) -> MatchResult:
        rng = np.random.default_rng(self.seed if seed is None else seed)
        a, b = to_uint8_rgb(imageA), to_uint8_rgb(imageB)
        H, W = a.shape[:2]
        Hb, Wb = b.shape[:2]
        sa, (sx, sy) = resize_max_side(a, self.max_side)
        # B at exactly A's matching size: flow needs equal sizes; the scale back to B's
        # full resolution is then per axis.
        sb = cv2.resize(b, (sa.shape[1], sa.shape[0]), interpolation=cv2.INTER_AREA) \
            if b.shape[:2] != sa.shape[:2] else b
        sbx, sby = sa.shape[1] / Wb, sa.shape[0] / Hb
        flow, cert = self.flow_and_certainty(to_gray(sa), to_gray(sb))
        h, w = cert.shape

        idx = sample_by_certainty(cert, self.num_matches, rng, self.sample_thresh)
        r, c = np.divmod(idx, w)
        fx, fy = flow[r, c, 0], flow[r, c, 1]
        ptsA = np.stack([(c + 0.5) / sx, (r + 0.5) / sy], axis=1)
        ptsB = np.stack([(c + fx + 0.5) / sbx, (r + fy + 0.5) / sby], axis=1)

        # Low-resolution warp: flow point-sampled at the grid cell centres (no averaging
        # across motion boundaries), certainty area-averaged over each cell.
        gh, gw = grid_shape(H, W, self.warp_side)
        centres = grid_centres(gh, gw, H, W)
        mx = (centres[..., 0] * sx - 0.5).astype(np.float32)  # COLMAP -> matching index
        my = (centres[..., 1] * sy - 0.5).astype(np.float32)
        f = cv2.remap(flow, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        warp = np.stack([(mx + f[..., 0] + 0.5) / sbx, (my + f[..., 1] + 0.5) / sby], axis=-1)
        warp_cert = cv2.resize(cert, (gw, gh), interpolation=cv2.INTER_AREA)
        return MatchResult(ptsA, ptsB, cert[r, c], warp=warp, warp_certainty=warp_cert)
