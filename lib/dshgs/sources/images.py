"""Sources made of image files: a plain folder of frames, the scene layout, DAVIS.

  frames   SOURCE/*.png|*.jpg|*.exr|*.tif          (sorted naturally; EXR/TIFF via OpenImageIO)
  scene    SOURCE/frames/* + optional masks/, background/, cameras.json
  davis    SOURCE/frames/*.jpg + SOURCE/masks/*.png (no cameras.json, no background/),
           or DAVIS's own tree: SOURCE = .../JPEGImages/<res>/<seq>, masks found in
           .../Annotations/<res>/<seq>

Only the frames are input here. masks/, background/ and cameras.json are ground truth
for `dshgs eval` (see sources/ground_truth.py) and never change what a Source returns.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DshgsError
from ..io import read_image
from .base import Source, SourceOptions, check_same_size, scan_images, select


def davis_annotations_for(frames_dir: Path) -> Path | None:
    """The Annotations folder matching a DAVIS .../JPEGImages/<res>/<seq> folder, if any."""
    parts = frames_dir.resolve().parts
    if "JPEGImages" not in parts:
        return None
    i = len(parts) - 1 - parts[::-1].index("JPEGImages")
    ann = Path(*parts[:i], "Annotations", *parts[i + 1:])
    return ann if ann.is_dir() else None


def layout_kind(root: Path) -> str | None:
    """'scene', 'davis' or 'frames' if `root` is a folder of image frames, else None."""
    if not root.is_dir():
        return None
    if (root / "frames").is_dir():
        if (root / "cameras.json").is_file() or (root / "background").is_dir():
            return "scene"
        return "davis" if (root / "masks").is_dir() else "scene"
    if davis_annotations_for(root) is not None:
        return "davis"
    return "frames"


def frames_dir_of(root: Path) -> Path:
    return root / "frames" if (root / "frames").is_dir() else root


class ImageFolderSource(Source):
    """Frames read from image files; no intrinsics or poses (K is None)."""

    def __init__(self, root: Path, options: SourceOptions, kind: str | None = None):
        super().__init__(root, options)
        self.kind = kind or layout_kind(self.root) or "frames"
        folder = frames_dir_of(self.root)
        files, skipped = scan_images(folder)
        self._skip(folder, skipped)
        if not files:
            raise DshgsError(f"{folder} holds no .png/.jpg/.exr/.tif frames; put frames there or "
                             "point SOURCE at a video file")
        keep = select(len(files), options, folder)
        self.files = [files[i] for i in keep]
        self.frame_names = [f.stem for f in self.files]
        self._set_native_size(check_same_size(self.files))

    def read_frame(self, i: int) -> np.ndarray:
        self._check_index(i)
        return self._finish(read_image(self.files[i]), self.files[i])

    def files_for_hash(self) -> list[Path]:
        return list(self.files)
