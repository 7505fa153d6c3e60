"""What every matcher returns, and the image/coordinate helpers they share.

Coordinates: every point is in pixels of the ORIGINAL (full-resolution) image in the
COLMAP convention: the image's top-left corner is (0, 0), pixel (row r, col c) has its
centre at (c + 0.5, r + 0.5). In that convention resizing is a plain scale, so a matcher
that works on a resized copy maps back with x_full = x_small * W / W_small (no +-0.5).
OpenCV's keypoints and optical flow use pixel indices (centre of pixel c is c), so a
matcher adds 0.5 once, where it leaves OpenCV.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import cv2
import numpy as np

from ..errors import DshgsError


@dataclass
class MatchResult:
    """Matches from image A to image B.

    ptsA, ptsB:     [N,2] float32 pixels (COLMAP convention, full resolution of A and B).
    certainty:      [N] float32 in [0, 1], the matcher's matchability of each match.
    warp:           dense backends only: [h,w,2] float32, the B pixel matched to the centre
                    of each cell of an h x w grid laid over A (`grid_centres`).
    warp_certainty: dense backends only: [h,w] float32 in [0, 1].
    """

    ptsA: np.ndarray
    ptsB: np.ndarray
    certainty: np.ndarray
    warp: np.ndarray | None = None
    warp_certainty: np.ndarray | None = None

    def __post_init__(self):
        self.ptsA = np.asarray(self.ptsA, np.float32).reshape(-1, 2)
        self.ptsB = np.asarray(self.ptsB, np.float32).reshape(-1, 2)
        self.certainty = np.asarray(self.certainty, np.float32).reshape(-1)
        if not len(self.ptsA) == len(self.ptsB) == len(self.certainty):
            raise DshgsError(f"MatchResult: ptsA {self.ptsA.shape}, ptsB {self.ptsB.shape} "
                             f"and certainty {self.certainty.shape} must have equal length")
        if self.warp is not None:
            self.warp = np.asarray(self.warp, np.float32)
            self.warp_certainty = np.asarray(self.warp_certainty, np.float32)

    def __len__(self) -> int:
        return len(self.ptsA)


class Matcher(Protocol):
    """A backend: build once with its conf, then `match` any number of pairs."""

    name: str
    dense: bool

    def match(self, imageA: np.ndarray, imageB: np.ndarray, seed: int | None = None
              ) -> MatchResult:
        """imageA, imageB: [H,W,3] RGB uint8 (or float in [0,1]); seed: for backends that
        sample (None = the backend's own seed)."""
        ...

    def match_in_sequence(self, i: int, j: int, image: Callable[[int], np.ndarray],
                          seed: int | None = None) -> MatchResult:
        """Frames i < j of one video (image: t -> [H,W,3]); a backend that can use the frames
        between (dense: chained flows) overrides PairMatcher's match(image(i), image(j))."""
        ...


class PairMatcher:
    """Mixin for backends that see two frames only: a sequence pair is a plain pair."""

    def match_in_sequence(self, i: int, j: int, image: Callable[[int], np.ndarray],
                          seed: int | None = None) -> MatchResult:
        return self.match(image(i), image(j), seed=seed)


# --------------------------------------------------------------------------- images


def to_uint8_rgb(image: np.ndarray) -> np.ndarray:
    """[H,W,3] uint8 or float in [0,1] (or [H,W] gray) -> [H,W,3] uint8 RGB."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise DshgsError(f"an image must be [H,W,3] RGB, got shape {img.shape}")
    img = img[..., :3]
    if img.dtype != np.uint8:
        img = np.clip(np.rint(img.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def resize_max_side(image: np.ndarray, max_side: int) -> tuple[np.ndarray, tuple[float, float]]:
    """Downscale (never upscale) so that max(H, W) <= max_side; 0 = keep the size.

    Returns (image, (sx, sy)) where sx = W_small / W and sy = H_small / H: a COLMAP
    point maps as x_small = x * sx, y_small = y * sy."""
    h, w = image.shape[:2]
    if max_side <= 0 or max(h, w) <= max_side:
        return image, (1.0, 1.0)
    s = max_side / max(h, w)
    ws, hs = max(1, int(round(w * s))), max(1, int(round(h * s)))
    small = cv2.resize(image, (ws, hs), interpolation=cv2.INTER_AREA)
    return small, (ws / w, hs / h)


def to_gray(image_rgb_u8: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image_rgb_u8, cv2.COLOR_RGB2GRAY)


def grid_shape(height: int, width: int, max_side: int) -> tuple[int, int]:
    """(h, w) of the low-resolution warp grid: the image's aspect, max side `max_side`."""
    s = min(1.0, max_side / max(height, width))
    return max(1, int(round(height * s))), max(1, int(round(width * s)))


def grid_centres(h: int, w: int, height: int, width: int) -> np.ndarray:
    """[h,w,2] float64 COLMAP pixel coordinates (x, y) of the centres of an h x w grid of
    equal cells laid over a width x height image: cell (r, c) -> ((c+.5) W/w, (r+.5) H/h)."""
    xs = (np.arange(w) + 0.5) * (width / w)
    ys = (np.arange(h) + 0.5) * (height / h)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx, gy], axis=-1)


# --------------------------------------------------------------------------- sampling


def sample_by_certainty(certainty: np.ndarray, num: int, rng: np.random.Generator,
                        threshold: float = 0.05) -> np.ndarray:
    """Draw up to `num` distinct flat indices of `certainty` with probability proportional
    to it, after RoMa's "threshold" rule (every value above `threshold` counts as 1, so
    confident cells are drawn uniformly and unsure ones rarely).

    Weighted sampling without replacement by exponential keys (Efraimidis-Spirakis):
    key = E / w with E ~ Exp(1); the `num` smallest keys are the sample. Cells with
    certainty 0 are never drawn. Returns sorted indices (int64)."""
    w = np.asarray(certainty, np.float64).reshape(-1).copy()
    w[~np.isfinite(w)] = 0.0
    w[w > threshold] = 1.0
    nz = np.flatnonzero(w > 0)
    if len(nz) <= num:
        return nz
    keys = rng.exponential(size=len(nz)) / w[nz]
    pick = np.argpartition(keys, num - 1)[:num]
    return np.sort(nz[pick])
