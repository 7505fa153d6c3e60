"""Ground truth that comes with some inputs, for `dshgs eval` ONLY (never for stages).

  scene   masks/<stem>.png, background/<stem>.png, cameras.json (K, world_to_camera)
  davis   masks/<stem>.png, or DAVIS's Annotations/<res>/<seq>/<stem>.png
  waymo   dynamic_masks/{t:03d}_{cam}.png and the cameras built from ego poses
  video, frames: nothing

Everything is aligned with the Source opened with the same options: the same kept
frames, resized to the same size, K scaled by the same factors.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import DshgsError
from ..io import read_image, read_json, read_mask
from .base import SourceOptions, resize_frame, scale_K
from .detect import open_source
from .images import davis_annotations_for, frames_dir_of
from .waymo import WaymoSource


@dataclass
class GroundTruth:
    """Per kept frame i (aligned with Source.frame_names):

    mask_files[i]        dynamic-mask file or None (the whole list is None if no masks/).
    background_files[i]  clean-background file or None (list None if no background/).
    world_to_camera[i]   [4,4] float64 (OpenCV axes) or None (list None if no cameras).
    K                    [3,3] float64 for width x height (COLMAP convention), or None.
    """

    frame_names: list[str]
    width: int
    height: int
    native_size: tuple[int, int]
    mask_files: list[Path | None] | None = None
    background_files: list[Path | None] | None = None
    K: np.ndarray | None = None
    world_to_camera: list[np.ndarray | None] | None = None
    extras: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return len(self.frame_names)

    @property
    def has_masks(self) -> bool:
        return self.mask_files is not None and any(f is not None for f in self.mask_files)

    @property
    def has_background(self) -> bool:
        return self.background_files is not None and any(
            f is not None for f in self.background_files)

    @property
    def has_cameras(self) -> bool:
        return self.world_to_camera is not None

    def read_mask(self, i: int) -> np.ndarray | None:
        """bool [height,width] dynamic mask of frame i, or None where there is none.

        Downsized with area averaging and thresholded at 0.5 (a pixel is dynamic if at
        least half of what it covers was)."""
        f = None if self.mask_files is None else self.mask_files[i]
        if f is None:
            return None
        m = read_mask(f)
        self._check_size(m, f)
        if (m.shape[1], m.shape[0]) == (self.width, self.height):
            return m
        area = cv2.resize(m.astype(np.float32), (self.width, self.height),
                          interpolation=cv2.INTER_AREA)
        return area >= 0.5

    def read_background(self, i: int) -> np.ndarray | None:
        """uint8 [height,width,3] clean background of frame i (resized like the frames)."""
        f = None if self.background_files is None else self.background_files[i]
        if f is None:
            return None
        img = read_image(f)
        self._check_size(img, f)
        return resize_frame(img, (self.width, self.height))

    def _check_size(self, img: np.ndarray, f: Path) -> None:
        if (img.shape[1], img.shape[0]) != self.native_size:
            w, h = self.native_size
            raise DshgsError(f"{f} is {img.shape[1]}x{img.shape[0]} but the frames are "
                             f"{w}x{h}; ground truth must match the frames")


def _by_stem(folder: Path, stems: list[str]) -> list[Path | None] | None:
    if not folder.is_dir():
        return None
    files = {}
    for p in folder.iterdir():
        if p.is_file() and p.suffix.lower() in (".png", ".jpg", ".jpeg"):
            # prefer PNG when both exist (masks must not be lossy)
            if p.stem not in files or p.suffix.lower() == ".png":
                files[p.stem] = p
    return [files.get(s) for s in stems]


def _scene_cameras(path: Path, source) -> tuple[np.ndarray | None, list | None]:
    """K (scaled to the source's size) and per-frame world_to_camera from cameras.json."""
    cams = read_json(path)
    try:
        K = np.asarray(cams["K"], np.float64).reshape(3, 3)
        size = (int(cams["width"]), int(cams["height"]))
        by_file = {}
        for fr in cams["frames"]:
            w2c = fr.get("world_to_camera")
            by_file[Path(fr["file"]).stem] = (None if w2c is None
                                              else np.asarray(w2c, np.float64).reshape(4, 4))
    except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as e:
        raise DshgsError(f"{path} does not follow the scene layout ({type(e).__name__}: {e}); "
                         "expected width, height, K and frames[].file/world_to_camera") from None
    bad = [n for n, T in by_file.items() if T is not None and not np.all(np.isfinite(T))]
    if size[0] <= 0 or size[1] <= 0 or not np.all(np.isfinite(K)) or not (K[0, 0] > 0 and K[1, 1] > 0) or bad:
        raise DshgsError(f"{path}: width/height must be > 0, K finite with focal lengths > 0 and every "
                         f"world_to_camera finite{f' (not {bad[0]})' if bad else ''}; fix or re-create it")
    K = scale_K(K, size, (source.width, source.height))
    return K, [by_file.get(n) for n in source.frame_names]


def load_ground_truth(path, options: SourceOptions | dict | None = None) -> GroundTruth:
    """Ground truth of the SOURCE at `path`, aligned with open_source(path, options).

    For evaluation only: stages must never call this.
    """
    src = open_source(path, options)
    gt = GroundTruth(frame_names=list(src.frame_names), width=src.width, height=src.height,
                     native_size=src.native_size)
    root = src.root
    if src.kind in ("scene", "davis", "frames"):
        masks = _by_stem(root / "masks", src.frame_names) if (root / "frames").is_dir() else None
        if masks is None:
            ann = davis_annotations_for(frames_dir_of(root))
            masks = _by_stem(ann, src.frame_names) if ann is not None else None
        gt.mask_files = masks
        if (root / "frames").is_dir():
            gt.background_files = _by_stem(root / "background", src.frame_names)
            if (root / "cameras.json").is_file():
                gt.K, gt.world_to_camera = _scene_cameras(root / "cameras.json", src)
    elif isinstance(src, WaymoSource):
        gt.mask_files = _by_stem(root / "dynamic_masks", src.frame_names)
        gt.K = src.K
        gt.world_to_camera = list(src.world_to_camera)
        gt.extras["sky_mask_files"] = _by_stem(root / "sky_masks", src.frame_names)
    return gt
