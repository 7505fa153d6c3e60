"""Stage 04's cameras in the normalised frame the Gaussians are trained in.

04_sfm/cameras.json (scene-layout format: width, height, K, frames[{file,
world_to_camera or null}]) and 04_sfm/normalization.json ({"center": [3], "scale": s})
give, for each registered frame, a world_to_camera [4,4] (OpenCV axes) and K [3,3]
(COLMAP pixel convention). Training happens in normalised world coordinates
x_norm = (x - center) * scale, where the scene fits a unit-ish sphere, so the 3DGS
learning rates mean the same on every scene. A camera maps x_norm to
s * (R x + t) = R x_norm + s (R center + t): the rotation is kept and the translation
becomes s (R center + t), i.e. camera coordinates are scaled by s too (pixels do not
change; camera depths are in normalised units).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .. import io
from ..errors import DshgsError


@dataclass
class Normalization:
    """x_norm = (x - center) * scale."""
    center: np.ndarray  # [3] float64, world units
    scale: float        # 1 / world units

    def apply(self, points: np.ndarray) -> np.ndarray:
        """World points [M,3] -> normalised [M,3]."""
        return (np.asarray(points, np.float64) - self.center) * self.scale

    def undo(self, points: np.ndarray) -> np.ndarray:
        """Normalised points [M,3] -> world [M,3]."""
        return np.asarray(points, np.float64) / self.scale + self.center

    def world_to_camera(self, T: np.ndarray) -> np.ndarray:
        """A world_to_camera [4,4] -> the same camera acting on normalised points."""
        T = np.asarray(T, np.float64)
        out = np.eye(4)
        out[:3, :3] = T[:3, :3]
        out[:3, 3] = self.scale * (T[:3, :3] @ self.center + T[:3, 3])
        return out

    def camera_to_world_units(self, T: np.ndarray) -> np.ndarray:
        """The inverse of `world_to_camera`: a camera acting on normalised points -> the same
        camera acting on world points (t = t_norm / scale - R center)."""
        T = np.asarray(T, np.float64)
        out = np.eye(4)
        out[:3, :3] = T[:3, :3]
        out[:3, 3] = T[:3, 3] / self.scale - T[:3, :3] @ self.center
        return out

    def to_json(self) -> dict:
        return {"center": [float(c) for c in self.center], "scale": float(self.scale)}


@dataclass
class Cameras:
    """Registered cameras at one render size, in the normalised frame.

    frame_ids: index into the source frames of each camera [C];
    viewmats [C,4,4] float32 normalised world_to_camera; Ks [C,3,3] float32 for
    width x height (the render size); full_width x full_height: the frames' own size.
    """
    frame_ids: list[int]
    viewmats: Tensor
    Ks: Tensor
    width: int
    height: int
    full_width: int
    full_height: int
    n_frames: int
    guessed: list[int] = field(default_factory=list)  # frame_ids whose pose 04 interpolated

    def trainable(self) -> "Cameras":
        """The same cameras without the interpolated ones (rendered from, never trained on)."""
        if not self.guessed:
            return self
        guessed = set(self.guessed)
        keep = [k for k, i in enumerate(self.frame_ids) if i not in guessed]
        if not keep:
            raise DshgsError("04_sfm gave every frame an interpolated pose: nothing to train on; check its log")
        return Cameras([self.frame_ids[k] for k in keep], self.viewmats[keep], self.Ks[keep], self.width,
                       self.height, self.full_width, self.full_height, self.n_frames)

    def at_size(self, width: int, height: int) -> "Cameras":
        """The same cameras rendering width x height pixels (K scaled per axis; in COLMAP's
        convention pixel coordinates scale without an offset)."""
        sx, sy = width / self.full_width, height / self.full_height
        S = torch.tensor([[sx, 0, 0], [0, sy, 0], [0, 0, 1]], dtype=self.Ks.dtype)
        full = self.full_Ks()
        return Cameras(self.frame_ids, self.viewmats, S @ full, int(width), int(height),
                       self.full_width, self.full_height, self.n_frames, self.guessed)

    def full_Ks(self) -> Tensor:
        sx, sy = self.full_width / self.width, self.full_height / self.height
        S = torch.tensor([[sx, 0, 0], [0, sy, 0], [0, 0, 1]], dtype=self.Ks.dtype)
        return S @ self.Ks

    def centers(self) -> Tensor:
        """Camera centres [C,3] in the normalised frame."""
        return torch.linalg.inv(self.viewmats.double())[:, :3, 3].float()


def refined_cameras_json(static_dir: Path | None) -> Path | None:
    """05_static's cameras.json (04's poses as 05 refined them with the Gaussians), None
    when 05 wrote none: the frozen static model lines up with the frames from these."""
    f = Path(static_dir) / "cameras.json" if static_dir is not None else None
    return f if f is not None and f.is_file() else None


def read_normalization(path: Path) -> Normalization:
    d = io.read_json(path)
    try:
        center = np.asarray(d["center"], np.float64).reshape(3)
        scale = float(d["scale"])
    except (KeyError, TypeError, ValueError) as e:
        raise DshgsError(f"{path}: expected {{\"center\": [x, y, z], \"scale\": s}} ({e}); "
                         "re-run 04_sfm") from None
    if not (np.all(np.isfinite(center)) and np.isfinite(scale) and scale > 0):
        raise DshgsError(f"{path}: center must be finite and scale > 0, got {d}; re-run 04_sfm")
    return Normalization(center, scale)


def read_cameras_json(path: Path, n_frames: int) -> tuple[int, int, np.ndarray, list]:
    """(width, height, K [3,3], world_to_camera [4,4] or None per frame) of a scene-layout
    cameras.json that must describe exactly `n_frames` frames, in frame order."""
    return _parse_cameras(io.read_json(path), path, n_frames)[:4]


def read_pose_sources(path: Path) -> list[str | None]:
    """Per frame of a cameras.json, how 04 got its pose: "sfm" (the mapper), "registered"
    (2D-3D registration to the model afterwards), "interpolated" (in time between
    registered neighbours), or None (no pose). Files without the field: "sfm" where a pose is."""
    return _pose_sources(io.read_json(path).get("frames") or [])


def _pose_sources(frames: list) -> list[str | None]:
    return [((f.get("pose_source") or "sfm") if isinstance(f, dict) and f.get("world_to_camera") is not None
             else None) for f in frames]


def _parse_cameras(d, path: Path, n_frames: int) -> tuple[int, int, np.ndarray, list, list]:
    """read_cameras_json's tuple plus the pose sources, from the parsed JSON."""
    try:
        width, height = int(d["width"]), int(d["height"])
        K = np.asarray(d["K"], np.float64).reshape(3, 3)
        frames = list(d["frames"])
    except (KeyError, TypeError, ValueError, OverflowError) as e:
        raise DshgsError(f"{path}: needs width, height, K [3,3] and frames ({e}); re-run 04_sfm") from None
    if width <= 0 or height <= 0 or not np.all(np.isfinite(K)) or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise DshgsError(f"{path}: width/height must be > 0 and K finite with focal lengths > 0; re-run 04_sfm")
    if len(frames) != n_frames:
        raise DshgsError(f"{path} lists {len(frames)} frames but the source has {n_frames}; "
                         "re-run 04_sfm on this source")
    poses = []
    for i, f in enumerate(frames):
        T = f.get("world_to_camera") if isinstance(f, dict) else None
        if T is None:
            poses.append(None)
            continue
        try:
            T = np.asarray(T, np.float64)
        except (TypeError, ValueError):
            T = np.zeros(0)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise DshgsError(f"{path}: frames[{i}].world_to_camera must be a finite 4x4 or null")
        poses.append(T)
    return width, height, K, poses, _pose_sources(frames)


def load_cameras(cameras_json: Path, norm: Normalization, n_frames: int, interpolated: bool = False) -> Cameras:
    """Cameras at full size of the frames that have a pose (null world_to_camera is skipped).
    Interpolated poses (pose_source "interpolated": a guess between registered neighbours,
    good enough to render from, not to supervise with) are left out unless `interpolated`
    (then listed in `guessed`; `.trainable()` drops them again)."""
    width, height, K, poses, sources = _parse_cameras(io.read_json(cameras_json), cameras_json, n_frames)
    ids = [i for i, T in enumerate(poses) if T is not None and (interpolated or sources[i] != "interpolated")]
    if not ids:
        raise DshgsError(f"{cameras_json}: no frame has a camera (all world_to_camera are null); "
                         "04_sfm registered nothing, check its log")
    vm = np.stack([norm.world_to_camera(poses[i]) for i in ids])
    if not np.all(np.isfinite(vm.astype(np.float32))):
        raise DshgsError(f"{cameras_json}: the cameras overflow once normalised (a scale or translation "
                         "too large for float32); re-run 04_sfm")
    Ks = np.repeat(K[None], len(ids), 0)
    return Cameras(ids, torch.from_numpy(vm).float(), torch.from_numpy(Ks).float(),
                   width, height, width, height, n_frames, [i for i in ids if sources[i] == "interpolated"])
