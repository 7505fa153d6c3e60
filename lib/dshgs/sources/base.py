"""What every source shares: options, frame selection, resizing with exact intrinsics.

Conventions (the whole package): frames are uint8 [H,W,3] RGB after selection and
resize; K [3,3] float64 is in COLMAP's pixel convention (the top-left pixel's centre is
(0.5, 0.5)); world_to_camera [4,4] float64 uses OpenCV camera axes (x right, y down,
z forward).
"""
from __future__ import annotations

import logging
import math
import re
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np

from ..errors import DshgsError
from ..geometry.intrinsics import guess_K  # noqa: F401  (sources.guess_K)
from ..io import natural_key  # noqa: F401  (re-exported: sources.natural_key)
from ..io import (OIIO_EXTENSIONS, check_declared_size, check_image_complete, declared_image_size,
                  oiio_image_size, read_image)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg") + OIIO_EXTENSIONS
log = logging.getLogger("dshgs.source")


@dataclass
class SourceOptions:
    """Options every source understands (`--set source.KEY=VALUE`).

    start, end, stride: frames kept are indices range(start, end, stride) of the source's
        own frame order (end=None: to the last frame; an end past the last is clipped).
    max_side: if set, frames are resized (cv2.INTER_AREA) so the longer side is at most
        max_side pixels; K is scaled by exactly the same per-axis factors.
    camera: which camera of a multi-camera layout (Waymo: 0 = front).
    focal: the lens's focal length as a multiple of the frames' longer side (e.g. 0.6 for a
        wide phone or dashcam lens, 1.2 for a normal one), for a source without intrinsics
        (a video, a folder of frames): K gets it, with the principal point at the centre,
        and counts as given. 04 says when a clip does not determine its focal and names this.
    """

    start: int = 0
    end: int | None = None
    stride: int = 1
    max_side: int | None = None
    camera: int = 0
    focal: float | None = None

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> "SourceOptions":
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise DshgsError(f"unknown source option(s) {', '.join(unknown)}; "
                             f"known: {', '.join(sorted(known))}")
        opts = cls(**d)
        opts.validate()
        return opts

    def validate(self) -> None:
        def _int(name, value, minimum, allow_none=False):
            if value is None and allow_none:
                return
            is_int = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
            if not is_int or value < minimum:
                raise DshgsError(f"source.{name}={value!r} must be an integer >= {minimum}"
                                 + (" or null" if allow_none else ""))

        _int("start", self.start, 0)
        _int("end", self.end, 1, allow_none=True)
        _int("stride", self.stride, 1)
        _int("max_side", self.max_side, 2, allow_none=True)
        _int("camera", self.camera, 0)
        if self.focal is not None:
            ok = isinstance(self.focal, (int, float, np.integer, np.floating)) and not isinstance(self.focal, bool)
            if not ok or not 0.05 <= float(self.focal) <= 20.0:
                raise DshgsError(f"source.focal={self.focal!r} must be a number in [0.05, 20]: the "
                                 "focal length as a multiple of the longer side (0.6: a wide lens)")
        if self.end is not None and self.end <= self.start:
            raise DshgsError(f"source.end={self.end} must be greater than "
                             f"source.start={self.start}")

    def to_dict(self) -> dict:
        return asdict(self)


def why_not_a_frame(p: Path) -> str | None:
    """Why the folder entry `p` is not read as a frame, or None if it is one."""
    if p.name.startswith("."):
        return "a hidden file"
    if p.is_symlink() and not p.exists():
        return "a dangling symlink"
    if p.is_dir():
        return "a folder"
    if not p.is_file():
        return "not a regular file (a FIFO, device or socket)"
    if p.suffix.lower() not in IMAGE_EXTENSIONS:
        return f"not a PNG/JPEG/EXR/TIFF frame ({p.suffix or 'no extension'})"
    return None


def scan_images(folder: Path) -> tuple[list[Path], list[dict]]:
    """(PNG/JPEG files directly in `folder`, or EXR/TIFF when there are no PNG/JPEG ones,
    naturally sorted; every other entry as
    {"file": name, "reason": why it is left out}). Nothing is left out unnamed."""
    files, skipped = [], []
    for p in folder.iterdir():
        why = why_not_a_frame(p)
        if why is None:
            files.append(p)
        else:
            skipped.append({"file": p.name, "reason": why})
    if any(p.suffix.lower() not in OIIO_EXTENSIONS for p in files):
        # beside PNG/JPEG frames an EXR/TIFF is a data pass (depth, flow), not a frame
        kept = [p for p in files if p.suffix.lower() not in OIIO_EXTENSIONS]
        skipped += [{"file": p.name, "reason": f"a {p.suffix.lower()} beside PNG/JPEG frames (a data pass, "
                     "not a frame)"} for p in files if p.suffix.lower() in OIIO_EXTENSIONS]
        files = kept
    files.sort(key=lambda p: natural_key(p.name))
    skipped.sort(key=lambda s: natural_key(s["file"]))
    return files, skipped


def list_images(folder: Path) -> list[Path]:
    """Image frames directly in `folder`, naturally sorted (see scan_images)."""
    return scan_images(folder)[0]


def warn_skipped(where: Path, skipped: list[dict], shown: int = 8) -> None:
    """One warning naming the entries of `where` a source leaves out, with the reasons."""
    if not skipped:
        return
    names = "; ".join(f"{s['file']!r} ({s['reason']})" for s in skipped[:shown])
    more = f"; and {len(skipped) - shown} more" if len(skipped) > shown else ""
    log.warning(f"{where}: left out {len(skipped)} input entr{'y' if len(skipped) == 1 else 'ies'}: "
                f"{names}{more} (all listed in the source artifact's source.json)")


def select(n: int, options: SourceOptions, where: Path) -> list[int]:
    """Indices of the frames kept by start/end/stride out of `n`; needs at least 2."""
    if n == 0:
        raise DshgsError(f"{where} has no frames; point SOURCE at a video, a folder of "
                         "PNG/JPEG/EXR/TIFF frames or a known layout")
    if n == 1:
        raise DshgsError(f"{where} has only 1 frame; at least 2 frames are needed")
    if options.start >= n:
        raise DshgsError(f"source.start={options.start} is past the last frame of {where} "
                         f"({n} frames); lower it")
    idx = list(range(n))[options.start:options.end:options.stride]
    if len(idx) < 2:
        raise DshgsError(f"source.start/end/stride ({options.start}/{options.end}/"
                         f"{options.stride}) keep {len(idx)} of the {n} frames of {where}; "
                         "at least 2 frames are needed")
    return idx


def resized_size(width: int, height: int, max_side: int | None) -> tuple[int, int]:
    """(width, height) after limiting the longer side to max_side (never enlarges)."""
    if max_side is None or max(width, height) <= max_side:
        return width, height
    s = max_side / max(width, height)
    # floor(x + 0.5): round half up, so the longer side lands on max_side exactly.
    return (max(1, int(math.floor(width * s + 0.5))), max(1, int(math.floor(height * s + 0.5))))


def scale_K(K: np.ndarray, old_size: tuple[int, int], new_size: tuple[int, int]) -> np.ndarray:
    """K' = diag(sx, sy, 1) @ K with s = new/old per axis.

    Exact in the COLMAP convention: the image rectangle [0,W]x[0,H] maps onto
    [0,W']x[0,H'] by x' = sx*x, so every projected point scales the same way.
    """
    sx = new_size[0] / old_size[0]
    sy = new_size[1] / old_size[1]
    return np.diag([sx, sy, 1.0]) @ np.asarray(K, np.float64)


def resize_frame(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize [H,W,C] to size=(W,H) with INTER_AREA (the right filter to shrink)."""
    if (img.shape[1], img.shape[0]) == size:
        return img
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file, from its header when possible (fast); a declared
    size that is empty or over the decoder limit is refused here, before any decoding."""
    if Path(path).suffix.lower() in OIIO_EXTENSIONS:
        return oiio_image_size(path)
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 18)  # a JPEG's SOF may follow a large EXIF segment
    except OSError:
        head = b""
    size = declared_image_size(head)
    if size is not None:
        check_declared_size(*size, path)
        return size
    try:
        from PIL import Image

        with Image.open(path) as im:
            return im.size
    except Exception:
        img = read_image(path)  # raises a DshgsError naming the file if unreadable
        return img.shape[1], img.shape[0]


def check_same_size(files: list[Path]) -> tuple[int, int]:
    """(width, height) shared by all files; DshgsError naming the first that differs,
    or the first that is empty or truncated (checked here, when the source opens, so a
    bad frame never gets as far as the artifact store)."""
    check_image_complete(files[0])
    size = image_size(files[0])
    for f in files[1:]:
        check_image_complete(f)
        s = image_size(f)
        if s != size:
            raise DshgsError(f"{f} is {s[0]}x{s[1]} but {files[0].name} is {size[0]}x{size[1]}; "
                             "all frames must share one resolution")
    return size


class Source:
    """A sequence of frames plus what the input itself knows about its camera.

    Attributes (set by subclasses):
      kind            "video", "frames", "scene", "davis" or "waymo".
      root            the SOURCE path.
      options         the SourceOptions applied.
      frame_names     [T] names of the kept frames in the source's own numbering.
      native_size     (width, height) of the files before resize.
      width, height   size of what read_frame returns.
      fps             frames per second of the kept sequence (fps / stride), or None.
      K               [3,3] float64 for the resized frames, or None if unknown.
      world_to_camera [T] of [4,4] float64 when the INPUT carries poses (Waymo ego
                      poses), else None. Ground truth is never exposed here.
    """

    kind: str = "?"

    def __init__(self, root: Path, options: SourceOptions):
        self.root = Path(root)
        self.options = options
        self.frame_names: list[str] = []
        self.native_size: tuple[int, int] = (0, 0)
        self.fps: float | None = None
        self.K: np.ndarray | None = None
        self.world_to_camera: list[np.ndarray] | None = None
        # input entries left out, [{"file", "reason"}]: warned about and kept in source.json
        self.skipped: list[dict] = []

    def _skip(self, where: Path, skipped: list[dict]) -> None:
        self.skipped.extend(skipped)
        warn_skipped(where, skipped)

    # size after resize, derived once native_size is known
    def _set_native_size(self, size: tuple[int, int]) -> None:
        self.native_size = size
        self.width, self.height = resized_size(size[0], size[1], self.options.max_side)

    def _set_native_K(self, K: np.ndarray) -> None:
        self.K = scale_K(K, self.native_size, (self.width, self.height))

    @property
    def num_frames(self) -> int:
        return len(self.frame_names)

    def read_frame(self, i: int) -> np.ndarray:
        """Frame i (0-based among the kept frames) as uint8 [height,width,3] RGB."""
        raise NotImplementedError

    def files_for_hash(self) -> list[Path]:
        """Every input file the kept frames (and K / poses) depend on."""
        raise NotImplementedError

    def _check_index(self, i: int) -> None:
        if not 0 <= i < self.num_frames:
            raise IndexError(f"frame {i} out of range (0..{self.num_frames - 1})")

    def _finish(self, img: np.ndarray, where: Path) -> np.ndarray:
        if (img.shape[1], img.shape[0]) != self.native_size:
            w, h = self.native_size
            raise DshgsError(f"{where} is {img.shape[1]}x{img.shape[0]} but the other frames "
                             f"are {w}x{h}; all frames must share one resolution")
        return resize_frame(img, (self.width, self.height))

    def __repr__(self) -> str:
        return (f"<{type(self).__name__} kind={self.kind} root={self.root} "
                f"frames={self.num_frames} {self.width}x{self.height}>")
