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

Adding a source is adding one module with a Source subclass and its line in detect.py.
"""
from __future__ import annotations

from .base import Source, SourceOptions, guess_K, natural_key
from .detect import detect_kind, open_source
from .ground_truth import GroundTruth, load_ground_truth
from .ingest import ingest

__all__ = ["Source", "SourceOptions", "GroundTruth", "open_source", "load_ground_truth",
           "ingest", "detect_kind", "guess_K", "natural_key"]
