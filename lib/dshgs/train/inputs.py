"""What both trainers read from upstream: frames, dynamic masks, static-pixel weights, the SfM points.

Frames come in as RGB 8-bit PNGs, masks as 0/255 dynamic masks (03_classify); both are
brought to the training size here. A pixel is supervised ("static", weight 1) only when
no dynamic pixel of the full-size mask, dilated by `dilate_px`, falls inside it: at a
reduced size a pixel that is partly dynamic carries some of the moving object's colour
and would teach the static model a ghost.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from .. import io
from ..errors import DshgsError


def load_frames(paths: list[Path], ids: list[int], width: int, height: int) -> Tensor:
    """Frames `ids` of `paths` as uint8 [C,H,W,3] RGB, resized (area) to width x height.
    Filled in place (3 bytes a pixel, no second stacked copy): 1800 frames at 480x270
    are 0.7 GB."""
    out = torch.empty((len(ids), height, width, 3), dtype=torch.uint8)
    for k, i in enumerate(ids):
        img = io.read_image(paths[i])
        if img.shape[1] != width or img.shape[0] != height:
            img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
        out[k] = torch.from_numpy(np.ascontiguousarray(img))
    return out


def as_float_image(img: Tensor) -> Tensor:
    """uint8 [..., 3] (load_frames) -> float32 in [0,1]; a float image as float32."""
    return img.float().div_(255.0) if img.dtype == torch.uint8 else img.float()


def dynamic_mask(mask_dir: Path | None, index: int, full_size: tuple[int, int]) -> np.ndarray:
    """bool [H,W] dynamic mask of frame `index` at full size (width, height); all False
    when `mask_dir` is None or holds no file for this frame (nothing moves there)."""
    w, h = full_size
    if mask_dir is None:
        return np.zeros((h, w), bool)
    f = Path(mask_dir) / f"{index:05d}.png"
    if not f.is_file():
        return np.zeros((h, w), bool)
    m = io.read_mask(f)
    if m.shape != (h, w):
        raise DshgsError(f"{f}: mask is {m.shape[1]}x{m.shape[0]} but frames are {w}x{h}; "
                         "re-run 03_classify on this source")
    return m


def static_weights(mask_dir: Path | None, ids: list[int], full_size: tuple[int, int],
                   width: int, height: int, dilate_px: int = 0) -> tuple[Tensor, list[float]]:
    """Static weights bool [C,H,W] (True = supervised) at width x height, and the dynamic
    fraction (after dilation, at full size) of each frame. bool, filled in place: one
    byte a pixel for a long clip (float32 was four, plus a stacked copy)."""
    kernel = None
    if dilate_px > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
    out = torch.empty((len(ids), height, width), dtype=torch.bool)
    fractions = []
    for k, i in enumerate(ids):
        dyn = dynamic_mask(mask_dir, i, full_size).astype(np.uint8)
        if kernel is not None and dyn.any():
            dyn = cv2.dilate(dyn, kernel)
        fractions.append(float(dyn.mean()))
        if dyn.shape != (height, width):
            # INTER_AREA averages: any dynamic pixel inside a low-res pixel makes it > 0.
            dyn = cv2.resize(dyn.astype(np.float32), (width, height), interpolation=cv2.INTER_AREA)
        out[k] = torch.from_numpy(dyn <= 0)
    return out, fractions
