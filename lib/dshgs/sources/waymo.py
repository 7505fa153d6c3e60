"""The EmerNeRF-processed Waymo layout (one scene folder, e.g. .../training/016).

  images/{t:03d}_{cam}.jpg   cam 0 front (1920x1280), 1 front-left, 2 front-right, 3/4 sides
  intrinsics/{cam}.txt       fx fy cx cy k1 k2 p1 p2 k3, one value per line
  extrinsics/{cam}.txt       4x4 camera-to-vehicle, Waymo camera axes (x fwd, y left, z up)
  ego_pose/{t:03d}.txt       4x4 vehicle-to-world
  dynamic_masks/, sky_masks/ ground truth / extras: never read by this source

Conversions (done here, once, so the rest of the code sees one convention):

  camera_to_world = ego_pose[t] @ extrinsic[cam] @ WAYMO_FROM_OPENCV
  world_to_camera = inverse(camera_to_world)          (OpenCV axes: x right, y down, z fwd)

  WAYMO_FROM_OPENCV maps OpenCV camera axes to Waymo camera axes: OpenCV z (forward) is
  Waymo x, OpenCV x (right) is Waymo -y, OpenCV y (down) is Waymo -z.

  Principal point: Waymo's (cx, cy) are already in the COLMAP convention (continuous
  coordinates, the image spans [0,W]x[0,H], pixel (0,0)'s centre at (0.5,0.5)), so K is
  used as is, with no +0.5. Evidence: Waymo's camera model (wdl_limited/camera/
  camera_model.cc) treats [0, width) as the image (`InImage`) and spans the rolling-shutter
  readout from 0 to width/height with the middle at 0.5*width; EmerNeRF casts the ray of
  integer pixel index x through (x + 0.5 - cx) / fx (datasets/base/pixel_source.py
  `get_rays`) and rescales cx by new/old size when resizing (datasets/waymo.py), which is
  exact only in that convention.

  Lens distortion (k1 k2 p1 p2 k3, OpenCV order) is small on these cameras; frames are
  NOT undistorted (as in EmerNeRF). The coefficients are exposed as `distortion`.

The world frame is Waymo's world frame unchanged (translations can be kilometres;
recentre downstream if float32 precision matters).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import DshgsError
from ..io import read_image
from .base import Source, SourceOptions, check_same_size, select, why_not_a_frame

# Columns are OpenCV axes expressed in Waymo camera axes (x fwd, y left, z up).
WAYMO_FROM_OPENCV = np.array([[0.0, 0.0, 1.0, 0.0],
                              [-1.0, 0.0, 0.0, 0.0],
                              [0.0, -1.0, 0.0, 0.0],
                              [0.0, 0.0, 0.0, 1.0]])

FPS = 10.0  # Waymo Open Dataset cameras are triggered at 10 Hz


def is_waymo(root: Path) -> bool:
    return root.is_dir() and all((root / d).is_dir()
                                 for d in ("images", "intrinsics", "extrinsics", "ego_pose"))


def _load_matrix(path: Path, shape: tuple[int, ...]) -> np.ndarray:
    if not path.is_file():
        raise DshgsError(f"{path} is missing or not a regular file; the EmerNeRF Waymo layout needs it")
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except (ValueError, UnicodeDecodeError) as e:
        detail = (str(e).splitlines() or [""])[0][:100]
        raise DshgsError(f"{path} is not a plain list of numbers ({detail}); re-create it") from None
    if m.size != int(np.prod(shape)):
        raise DshgsError(f"{path} holds {m.size} numbers, expected {int(np.prod(shape))}; "
                         "re-create it")
    m = m.reshape(shape)
    if not np.all(np.isfinite(m)):
        raise DshgsError(f"{path} holds NaN/Inf; re-create it")
    return m


def timesteps(root: Path, camera: int, skipped: list | None = None) -> dict[int, Path]:
    """{t: image path} for one camera, sorted by t. Entries of images/ that are no
    camera's image ({t}_{cam}.jpg, a readable file) are appended to `skipped` with why."""
    pat = re.compile(rf"^(\d+)_{camera}\.jpe?g$", re.IGNORECASE)
    any_cam = re.compile(r"^(\d+)_(\d+)\.(jpe?g|png)$", re.IGNORECASE)
    found = {}
    for p in (root / "images").iterdir():
        m = pat.match(p.name)
        why = why_not_a_frame(p)
        if m and why is None:
            found[int(m.group(1))] = p
        elif skipped is not None and (why is not None or not any_cam.match(p.name)):
            skipped.append({"file": f"images/{p.name}", "reason": why or f"not named {{t:03d}}_{camera}.jpg"})
    return dict(sorted(found.items()))


def camera_to_world(ego_pose: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
    """[4,4] OpenCV-axes camera-to-world from a vehicle-to-world pose and a Waymo
    camera-to-vehicle extrinsic."""
    return ego_pose @ extrinsic @ WAYMO_FROM_OPENCV


def intrinsics_K(values: np.ndarray) -> np.ndarray:
    """[3,3] K (COLMAP convention, see module doc) from fx fy cx cy [k1 k2 p1 p2 k3]."""
    fx, fy, cx, cy = values[:4]
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _world_to_camera(pose: np.ndarray, extrinsic: np.ndarray, pose_path: Path, extr_path: Path) -> np.ndarray:
    """inverse(camera_to_world), refusing a pose or extrinsic that is not a rigid motion
    (a singular or scaled matrix would give a silently wrong camera)."""
    for m, where in ((pose, pose_path), (extrinsic, extr_path)):
        R = m[:3, :3]
        if not (np.allclose(R @ R.T, np.eye(3), atol=1e-3) and np.allclose(m[3], [0, 0, 0, 1])):
            raise DshgsError(f"{where} is not a rigid transform (rotation + translation, last row 0 0 0 1); "
                             "re-create it")
    return np.linalg.inv(camera_to_world(pose, extrinsic))


class WaymoSource(Source):
    kind = "waymo"

    def __init__(self, root: Path, options: SourceOptions):
        super().__init__(root, options)
        cam = options.camera
        intr_path = root / "intrinsics" / f"{cam}.txt"
        if not intr_path.is_file():
            have = sorted(p.stem for p in (root / "intrinsics").glob("*.txt") if p.is_file())
            raise DshgsError(f"source.camera={cam}: {intr_path} does not exist or is not a regular file; "
                             f"set source.camera to one of the cameras available: {', '.join(have) or 'none'}")
        skipped: list[dict] = []
        images = timesteps(root, cam, skipped)
        self._skip(root / "images", skipped)
        if not images:
            raise DshgsError(f"{root / 'images'} holds no images of camera {cam} "
                             f"(expected names like 000_{cam}.jpg)")
        all_t = list(images)
        keep = select(len(all_t), options, root / "images")
        self.timesteps = [all_t[i] for i in keep]
        self.files = [images[t] for t in self.timesteps]
        self.frame_names = [p.stem for p in self.files]
        self._set_native_size(check_same_size(self.files))

        self._intr_path = intr_path
        self._extr_path = root / "extrinsics" / f"{cam}.txt"
        self._pose_paths = [root / "ego_pose" / f"{t:03d}.txt" for t in self.timesteps]
        intr = _load_matrix(intr_path, (9,))
        self.distortion = intr[4:9].copy()
        self._set_native_K(intrinsics_K(intr))
        extrinsic = _load_matrix(self._extr_path, (4, 4))
        if not (intr[0] > 0 and intr[1] > 0):
            raise DshgsError(f"{intr_path}: focal lengths fx={intr[0]:g} fy={intr[1]:g} must be > 0; re-create it")
        self.world_to_camera = [_world_to_camera(_load_matrix(p, (4, 4)), extrinsic, p, self._extr_path)
                                for p in self._pose_paths]
        self.fps = FPS / options.stride

    def read_frame(self, i: int) -> np.ndarray:
        self._check_index(i)
        return self._finish(read_image(self.files[i]), self.files[i])

    def files_for_hash(self) -> list[Path]:
        return [*self.files, self._intr_path, self._extr_path, *self._pose_paths]
