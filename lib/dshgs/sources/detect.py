"""Which kind of source a SOURCE path is, and opening it as that kind (the detection order is
the package docstring's). A module of its own so that ground_truth.py, which opens the source
it aligns with, need not import the package that re-exports it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

from ..errors import DshgsError
from .base import IMAGE_EXTENSIONS, Source, SourceOptions
from .colmap_input import ColmapProjectSource, is_colmap_project
from .images import ImageFolderSource, layout_kind
from .nerfstudio import NerfstudioSource, is_nerfstudio
from .video_file import VideoSource, is_video
from .waymo import WaymoSource, is_waymo


def _options(options: SourceOptions | Mapping | None) -> SourceOptions:
    if isinstance(options, SourceOptions):
        options.validate()
        return options
    return SourceOptions.from_dict(options)


def detect_kind(path) -> str:
    """The kind of source at `path` ("waymo", "nerfstudio", "colmap", "scene", "davis", "video", "frames")."""
    path = Path(path)
    if not path.exists():
        raise DshgsError(f"SOURCE {path} does not exist; give a video file, a folder of "
                         "frames, a scene folder, or a dataset name from pipeline.yaml")
    if path.is_dir():
        if is_waymo(path):
            return "waymo"
        if is_nerfstudio(path):
            return "nerfstudio"
        if is_colmap_project(path):
            return "colmap"
        return layout_kind(path)
    if is_video(path):
        return "video"
    if path.suffix.lower() in IMAGE_EXTENSIONS:
        raise DshgsError(f"SOURCE {path} is a single image; at least 2 frames are needed: "
                         "point SOURCE at the folder of frames")
    raise DshgsError(f"SOURCE {path} is neither a folder nor a known video type "
                     f"({path.suffix or 'no extension'}); give a video file or a folder of frames")


def open_source(path, options: SourceOptions | Mapping | None = None) -> Source:
    """Open the SOURCE at `path` with `options` (SourceOptions or a dict of them)."""
    path = Path(path)
    opts = _options(options)
    kind = detect_kind(path)
    if kind == "waymo":
        return WaymoSource(path, opts)
    if kind == "video":
        return VideoSource(path, opts)
    if kind == "nerfstudio":
        return NerfstudioSource(path, opts)
    if kind == "colmap":
        return ColmapProjectSource(path, opts)
    return ImageFolderSource(path, opts, kind=kind)
