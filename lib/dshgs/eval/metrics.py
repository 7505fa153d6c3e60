"""Mask and image metrics with their usual definitions (DAVIS J/F, PSNR, SSIM).

Masks are boolean [H,W] arrays (anything non-zero is foreground). Images are float
arrays in [0,1], [H,W,C] or [H,W]; they are converted to float64 before any sum.
A metric with nothing to measure (an empty `mask`) returns None rather than a number.

The pose metrics live in `dshgs.eval.pose` and are re-exported here so that every
metric can be imported from this one module.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from ..errors import DshgsError
from .pose import pose_errors, umeyama_sim3  # noqa: F401  (re-export)

# SSIM constants (Wang et al. 2004) for images on [0,1]; the window matches
# skimage.metrics.structural_similarity(gaussian_weights=True, sigma=1.5,
# use_sample_covariance=False, data_range=1): truncate 3.5 -> radius 5 -> 11 taps.
SSIM_SIGMA = 1.5
SSIM_RADIUS = 5
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def _as_mask(m: np.ndarray, name: str) -> np.ndarray:
    m = np.asarray(m)
    if m.ndim != 2:
        raise DshgsError(f"{name}: expected a [H,W] mask, got shape {m.shape}; pass one channel")
    return m != 0 if m.dtype != bool else m


def _same_shape(a: np.ndarray, b: np.ndarray, what: str) -> None:
    if a.shape != b.shape:
        raise DshgsError(f"{what}: shapes differ ({a.shape} vs {b.shape}); resize one to the other first")


# --------------------------------------------------------------------------- masks
def jaccard(pred: np.ndarray, gt: np.ndarray) -> float:
    """Region similarity J = |pred & gt| / |pred | gt| of two [H,W] masks.

    Both empty -> 1.0 (the DAVIS convention: nothing to find, nothing found).
    """
    p, g = _as_mask(pred, "jaccard pred"), _as_mask(gt, "jaccard gt")
    _same_shape(p, g, "jaccard")
    union = np.count_nonzero(p | g)
    if union == 0:
        return 1.0
    return float(np.count_nonzero(p & g) / union)


def instance_oracle(ids: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """bool [H,W]: the instances of one frame's id map `ids` (0 = none) more than half of
    whose pixels are ground truth: the best mask any verdict per (instance, frame) can give
    with those instances (the id map is resized, nearest, to the ground truth's size)."""
    import cv2

    g = _as_mask(gt, "gt")
    idm = np.asarray(ids).astype(np.int64)
    if idm.shape != g.shape:
        idm = cv2.resize(idm.astype(np.float32), g.shape[::-1], interpolation=cv2.INTER_NEAREST).astype(np.int64)
    n = np.bincount(idm.ravel())
    inside = np.bincount(idm.ravel(), weights=g.ravel().astype(np.float64), minlength=len(n))
    pick = np.flatnonzero((inside * 2 > n) & (np.arange(len(n)) > 0))
    return np.isin(idm, pick)


def seg2bmap(seg: np.ndarray) -> np.ndarray:
    """Boundary map [H,W] bool of a mask, as DAVIS's seg2bmap (D. Martin, BSDS).

    A pixel is on the boundary when it differs from its right, lower or lower-right
    neighbour, so boundaries are 1 pixel wide and lie half a pixel towards the origin
    from the true edge. The image border itself is not a boundary: in the last row only
    the right neighbour counts, in the last column only the lower one.
    """
    s = _as_mask(seg, "seg2bmap")
    e = np.zeros_like(s)  # right neighbour
    so = np.zeros_like(s)  # lower neighbour
    se = np.zeros_like(s)  # lower-right neighbour
    e[:, :-1] = s[:, 1:]
    so[:-1, :] = s[1:, :]
    se[:-1, :-1] = s[1:, 1:]
    b = (s ^ e) | (s ^ so) | (s ^ se)
    b[-1, :] = s[-1, :] ^ e[-1, :]
    b[:, -1] = s[:, -1] ^ so[:, -1]
    b[-1, -1] = False
    return b


def _disk(radius: int) -> np.ndarray:
    """skimage.morphology.disk: the integer points with x^2 + y^2 <= r^2, uint8."""
    r = int(radius)
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    return (x * x + y * y <= r * r).astype(np.uint8)


def boundary_tolerance_px(shape: tuple[int, int], bound_th: float = 0.008) -> int:
    """DAVIS tolerance radius: bound_th pixels when bound_th >= 1, else ceil(bound_th * diagonal)."""
    if bound_th >= 1:
        return int(bound_th)
    return int(math.ceil(bound_th * math.hypot(shape[0], shape[1])))


def boundary_prf(pred: np.ndarray, gt: np.ndarray, bound_th: float = 0.008) -> tuple[float, float, float]:
    """DAVIS boundary (F, precision, recall) of two [H,W] masks (db_eval_boundary, DAVIS 2016).

    Boundaries come from `seg2bmap`; a boundary pixel of one mask is matched when it lies
    within a disk of radius `boundary_tolerance_px(shape, bound_th)` of the other mask's
    boundary (binary dilation). precision = matched pred pixels / pred boundary pixels,
    recall = matched gt pixels / gt boundary pixels, F = 2PR / (P + R) (0 when P + R = 0).
    Empty boundaries follow DAVIS: pred empty only -> P=1, R=0; gt empty only -> P=0, R=1;
    both empty -> P=R=F=1.
    """
    p, g = _as_mask(pred, "boundary_f pred"), _as_mask(gt, "boundary_f gt")
    _same_shape(p, g, "boundary_f")
    kernel = _disk(boundary_tolerance_px(p.shape, bound_th))
    pb, gb = seg2bmap(p), seg2bmap(g)
    # cv2.dilate pads with -inf by default, so nothing outside the image counts.
    p_dil = cv2.dilate(pb.astype(np.uint8), kernel) > 0
    g_dil = cv2.dilate(gb.astype(np.uint8), kernel) > 0
    n_p, n_g = int(pb.sum()), int(gb.sum())
    if n_p == 0 and n_g == 0:
        precision, recall = 1.0, 1.0
    elif n_p == 0:
        precision, recall = 1.0, 0.0
    elif n_g == 0:
        precision, recall = 0.0, 1.0
    else:
        precision = np.count_nonzero(pb & g_dil) / n_p
        recall = np.count_nonzero(gb & p_dil) / n_g
    f = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return float(f), float(precision), float(recall)


def boundary_f(pred: np.ndarray, gt: np.ndarray, bound_th: float = 0.008) -> float:
    """DAVIS boundary F-measure of two [H,W] masks; see `boundary_prf` for the definition."""
    return boundary_prf(pred, gt, bound_th)[0]


# --------------------------------------------------------------------------- images
def _as_image(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3:
        raise DshgsError(f"{name}: expected an [H,W,C] or [H,W] image, got shape {a.shape}")
    return a


def _pixel_mask(mask: np.ndarray | None, shape: tuple[int, int], name: str) -> np.ndarray | None:
    if mask is None:
        return None
    m = _as_mask(mask, name)
    if m.shape != tuple(shape):
        raise DshgsError(f"{name}: mask shape {m.shape} differs from the image's {tuple(shape)}")
    return m


def mse(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    """Mean squared error over all channels of the pixels in `mask` (all pixels if None).

    None when `mask` selects no pixel.
    """
    x, y = _as_image(a, "mse a"), _as_image(b, "mse b")
    _same_shape(x, y, "mse")
    m = _pixel_mask(mask, x.shape[:2], "mse mask")
    d = (x - y) ** 2
    if m is not None:
        if not m.any():
            return None
        d = d[m]
    return float(d.mean())


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    """PSNR in dB of two [0,1] images: 10 log10(1 / MSE), MSE over `mask` pixels if given.

    Identical images (MSE = 0) give float('inf'); an empty mask gives None.
    """
    e = mse(a, b, mask)
    if e is None:
        return None
    if e == 0.0:
        return math.inf
    return float(10.0 * math.log10(1.0 / e))


def gaussian_window_1d(sigma: float = SSIM_SIGMA, radius: int = SSIM_RADIUS) -> np.ndarray:
    """Normalised 1-D Gaussian taps [2r+1] float64 (the separable SSIM window)."""
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-(x * x) / (2.0 * sigma * sigma))
    return w / w.sum()


def ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SSIM map [H-10, W-10] float64 of two [0,1] images, averaged over channels.

    Per channel: local means, variances and covariance under an 11x11 Gaussian window
    (sigma 1.5, normalised, population statistics), then
    SSIM = (2 mu_a mu_b + C1)(2 cov + C2) / ((mu_a^2 + mu_b^2 + C1)(var_a + var_b + C2)),
    C1 = 0.01^2, C2 = 0.03^2. Only pixels whose whole window lies inside the image are
    kept (a 5-pixel border is cropped), which is what skimage's structural_similarity
    averages over, so no border rule enters the result.
    """
    x, y = _as_image(a, "ssim a"), _as_image(b, "ssim b")
    _same_shape(x, y, "ssim")
    h, w = x.shape[:2]
    r = SSIM_RADIUS
    if h < 2 * r + 1 or w < 2 * r + 1:
        raise DshgsError(f"ssim: image {w}x{h} is smaller than the 11x11 window; use images of at least 11x11")
    k = gaussian_window_1d()

    def blur(img: np.ndarray) -> np.ndarray:
        out = cv2.sepFilter2D(img, cv2.CV_64F, k, k, borderType=cv2.BORDER_REFLECT)
        return out[r : h - r, r : w - r]

    maps = []
    for c in range(x.shape[2]):  # per plane: faster than one multi-channel pass here
        xc, yc = np.ascontiguousarray(x[:, :, c]), np.ascontiguousarray(y[:, :, c])
        mx, my = blur(xc), blur(yc)
        vx = blur(xc * xc) - mx * mx
        vy = blur(yc * yc) - my * my
        cxy = blur(xc * yc) - mx * my
        num = (2 * mx * my + SSIM_C1) * (2 * cxy + SSIM_C2)
        den = (mx * mx + my * my + SSIM_C1) * (vx + vy + SSIM_C2)
        maps.append(num / den)
    return np.mean(maps, axis=0)


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    """Mean SSIM of two [0,1] images (see `ssim_map`), over `mask` pixels if given.

    With a mask, the map is averaged over the mask pixels that lie at least 5 pixels
    from the border; None when there are none.
    """
    return ssim_from_map(ssim_map(a, b), mask)


def ssim_from_map(smap: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    """Mean of an `ssim_map` [H-10, W-10], over the [H,W] `mask`'s pixels if given (None if none).

    Lets one map serve the all-pixel and the masked figure.
    """
    if mask is None:
        return float(smap.mean())
    r = SSIM_RADIUS
    h, w = smap.shape[0] + 2 * r, smap.shape[1] + 2 * r
    m = _pixel_mask(mask, (h, w), "ssim mask")[r : h - r, r : w - r]
    if not m.any():
        return None
    return float(smap[m].mean())
