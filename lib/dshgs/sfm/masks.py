"""Dynamic masks (stage 03: 255 = moving) turned into COLMAP feature masks, and checked.

COLMAP reads, for image `<name>`, the mask `<mask_dir>/<name>.png` and drops every keypoint
whose pixel is black (0) there. We write 255 where the scene is static and 0 on the
dynamic mask grown by `dilate_px`, because a SIFT keypoint just outside an object still
describes a patch that overlaps it.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap

from .. import io
from ..errors import DshgsError


def colmap_mask_path(mask_dir: Path, image_name: str) -> Path:
    """COLMAP's naming: the image file name plus ".png" (00000.png -> 00000.png.png)."""
    return Path(mask_dir) / f"{image_name}.png"


def dilate(mask: np.ndarray, px: int) -> np.ndarray:
    """bool [H,W] grown by a disc of radius `px` pixels (px <= 0: unchanged)."""
    if px <= 0:
        return mask.astype(bool)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(mask.astype(np.uint8), disc) > 0


def write_colmap_masks(dynamic_dir: Path, image_names: list[str], size: tuple[int, int],
                       out_dir: Path, dilate_px: int) -> list[float]:
    """Write one COLMAP mask per frame into `out_dir`; return each frame's ignored fraction.

    dynamic_dir holds 03_classify's masks/{i:05d}.png (0/255 uint8 [H,W], frame i in the
    sorted frame order); size is the frames' (W, H).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    fractions = []
    for i, name in enumerate(image_names):
        path = Path(dynamic_dir) / f"{i:05d}.png"
        if not path.is_file():
            raise DshgsError(f"03_classify mask {path} is missing (frame {i} of {len(image_names)}); "
                             "re-run 03_classify on this source")
        dynamic = io.read_mask(path)
        if (dynamic.shape[1], dynamic.shape[0]) != tuple(size):
            raise DshgsError(f"03_classify mask {path} is {dynamic.shape[1]}x{dynamic.shape[0]} but "
                             f"the frames are {size[0]}x{size[1]}; re-run 03_classify on this source")
        ignore = dilate(dynamic, dilate_px)
        cv2.imwrite(str(colmap_mask_path(out_dir, name)), np.where(ignore, 0, 255).astype(np.uint8))
        fractions.append(float(ignore.mean()))
    return fractions


def kept_by_mask(mask_dir: Path, image_name: str, xy: np.ndarray) -> np.ndarray | None:
    """[K] bool: the points xy [K,2] (COLMAP pixels) lie on pixels the image's COLMAP mask
    keeps (non-zero); None when the image has no mask file."""
    mask = cv2.imread(str(colmap_mask_path(mask_dir, image_name)), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        return None
    # COLMAP convention: pixel (col, row) spans [col, col+1) x [row, row+1)
    col = np.clip(np.floor(xy[:, 0]).astype(int), 0, mask.shape[1] - 1)
    row = np.clip(np.floor(xy[:, 1]).astype(int), 0, mask.shape[0] - 1)
    return mask[row, col] > 0


def keypoints_on_masked_pixels(database: Path, mask_dir: Path) -> dict[str, int]:
    """Per image name, how many stored keypoints sit on a pixel the COLMAP mask ignores.

    The guarantee that no keypoint lands on a moving object must not rest on COLMAP's
    mask naming alone, so the pipeline checks it (expect all zeros).
    """
    counts = {}
    db = pycolmap.Database.open(str(database))
    try:
        for image in db.read_all_images():
            kept = kept_by_mask(mask_dir, image.name, db.read_keypoints(image.image_id)[:, :2])
            if kept is not None:
                counts[image.name] = int((~kept).sum())
    finally:
        db.close()
    return counts
