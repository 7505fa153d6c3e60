"""A nerfstudio dataset as a source: SOURCE/transforms.json + the images it lists.

    transforms.json  {"camera_model", "fl_x", "fl_y", "cx", "cy", "w", "h",
                      ["k1", "k2", "p1", "p2", "k3"], "frames": [{"file_path",
                      "transform_matrix" (camera-to-world, OpenGL axes), ...}]}
                     (per-frame intrinsics are accepted when every frame has the same)

What `ns-process-data` writes, and what `dshgs export` writes (its transforms.json lists
colmap/images). Frames are taken in the natural order of their file paths. The poses are
the input's own: world_to_camera = inv(transform_matrix @ diag(1, -1, -1, 1)) (OpenGL ->
OpenCV camera axes), so stage 04 keeps them (`poses: auto` -> known) and only triangulates.
K comes from fl_x, fl_y, cx, cy (nerfstudio's pixel convention is COLMAP's), scaled when
the image files are not w x h; OPENCV distortion k1, k2, p1, p2 (, k3) is passed on.
Masks (mask_path) are not input: the pipeline finds the moving pixels itself.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import DshgsError
from ..io import read_image
from .base import Source, SourceOptions, check_same_size, natural_key, select

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
SUPPORTED_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE")


def is_nerfstudio(root: Path) -> bool:
    """A folder whose transforms.json has a list of frames with file paths."""
    f = Path(root) / "transforms.json"
    if not f.is_file():
        return False
    try:
        d = json.loads(f.read_text())
        return isinstance(d, dict) and isinstance(d.get("frames"), list) and all(
            isinstance(fr, dict) and "file_path" in fr for fr in d["frames"])
    except (OSError, ValueError):
        return False


def _intrinsics(d: dict, frames: list[dict], where: Path) -> tuple[np.ndarray, tuple[float, float], np.ndarray | None]:
    """(K [3,3], declared (w, h), distortion [5] or None) shared by every frame."""
    keys = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "p1", "p2", "k3", "camera_model")
    seen = set()
    for fr in frames:
        merged = {k: fr.get(k, d.get(k)) for k in keys}
        seen.add(json.dumps(merged, sort_keys=True))
    if len(seen) != 1:
        raise DshgsError(f"{where}: frames have different intrinsics; dshgs needs one camera "
                         "(split the dataset per camera)")
    c = json.loads(seen.pop())
    model = c.get("camera_model") or "OPENCV"
    if model not in SUPPORTED_MODELS:
        raise DshgsError(f"{where}: camera_model {model!r} is not supported; use one of "
                         f"{', '.join(SUPPORTED_MODELS)} (undistort fisheye footage first)")
    try:
        fx, fy = float(c["fl_x"]), float(c["fl_y"] if c["fl_y"] is not None else c["fl_x"])
        w, h = float(c["w"]), float(c["h"])
        cx = float(c["cx"]) if c["cx"] is not None else w / 2
        cy = float(c["cy"]) if c["cy"] is not None else h / 2
    except (KeyError, TypeError, ValueError):
        raise DshgsError(f"{where}: needs fl_x (fl_y), w, h (cx, cy) as numbers") from None
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy, w, h)) or min(fx, fy, w, h) <= 0:
        raise DshgsError(f"{where}: fl_x, fl_y, w, h must be finite and > 0")
    dist = np.array([float(c.get(k) or 0.0) for k in ("k1", "k2", "p1", "p2", "k3")])
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, (w, h), (dist if np.any(dist != 0) else None)


def world_to_camera_of(transform_matrix) -> np.ndarray:
    """OpenCV world_to_camera [4,4] of a nerfstudio camera-to-world (OpenGL axes) matrix."""
    T = np.asarray(transform_matrix, np.float64)
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("transform_matrix must be a finite 4x4 (or 3x4) matrix")
    return np.linalg.inv(T @ GL_TO_CV)


class NerfstudioSource(Source):
    kind = "nerfstudio"

    def __init__(self, root: Path, options: SourceOptions):
        super().__init__(root, options)
        self._json = self.root / "transforms.json"
        d = json.loads(self._json.read_text())
        frames = sorted(d["frames"], key=lambda fr: natural_key(str(fr["file_path"])))
        missing = [fr["file_path"] for fr in frames if not (self.root / fr["file_path"]).is_file()]
        if missing:
            raise DshgsError(f"{self._json}: {len(missing)} listed image(s) do not exist, e.g. "
                             f"{self.root / missing[0]}; fix file_path or restore the images")
        keep = select(len(frames), options, self._json)
        frames = [frames[i] for i in keep]
        self.files = [self.root / fr["file_path"] for fr in frames]
        self.frame_names = [f.stem for f in self.files]
        self._set_native_size(check_same_size(self.files))
        K, declared, self.distortion = _intrinsics(d, frames, self._json)
        if declared != self.native_size:  # images written at another size than w x h
            K = np.diag([self.native_size[0] / declared[0], self.native_size[1] / declared[1], 1.0]) @ K
        self._set_native_K(K)
        try:
            self.world_to_camera = [world_to_camera_of(fr["transform_matrix"]) for fr in frames]
        except (KeyError, ValueError, np.linalg.LinAlgError) as e:
            raise DshgsError(f"{self._json}: every frame needs an invertible 4x4 transform_matrix ({e})") from None
        fps = d.get("fps")
        self.fps = float(fps) / options.stride if isinstance(fps, (int, float)) and fps > 0 else None

    def read_frame(self, i: int) -> np.ndarray:
        self._check_index(i)
        return self._finish(read_image(self.files[i]), self.files[i])

    def files_for_hash(self) -> list[Path]:
        return [*self.files, self._json]
