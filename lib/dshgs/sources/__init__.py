"""Input sources, auto-detected from a SOURCE path.

    src = open_source("clip.mp4", SourceOptions(max_side=480))
    src.kind, src.num_frames, src.width, src.height, src.fps, src.K, src.world_to_camera
    img = src.read_frame(0)                      # uint8 [H,W,3] RGB, already resized
    ingest(src, out_dir)                         # what the pipeline's "source" step stores
    gt = load_ground_truth(path, options)        # masks / background / cameras, eval only

Detection order (first match wins):
  waymo   a folder with images/, intrinsics/, extrinsics/, ego_pose/   (waymo.py)
  nerfstudio  a folder with transforms.json listing its frames        (nerfstudio.py)
  colmap  a folder with images/ and sparse/0 (or sparse/) holding a model (colmap_input.py)
  scene   a folder with frames/ (+ masks/, background/, cameras.json)  (images.py)
  davis   frames/ + masks/ only, or DAVIS's JPEGImages/<res>/<seq>      (images.py)
  video   a file with a video extension (OpenCV)                       (video_file.py)
  frames  any other folder: its PNG/JPEG/EXR/TIFF files                (images.py)

Adding a source is adding one module with a Source subclass and one line in `_detect`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

from ..errors import DshgsError
from .base import IMAGE_EXTENSIONS, Source, SourceOptions, guess_K, natural_key
from .ground_truth import GroundTruth, load_ground_truth
from .images import ImageFolderSource, layout_kind
from .ingest import ingest
from .colmap_input import ColmapProjectSource, is_colmap_project
from .nerfstudio import NerfstudioSource, is_nerfstudio
from .video_file import VideoSource, is_video
from .waymo import WaymoSource, is_waymo

__all__ = ["Source", "SourceOptions", "GroundTruth", "open_source", "load_ground_truth",
           "ingest", "detect_kind", "guess_K", "natural_key"]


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
