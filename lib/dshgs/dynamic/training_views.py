"""What stage 06 trains on: every frame, its dynamic mask and its camera, at one size.

Cameras come from 04_sfm in the normalised frame the static model was trained in (see
cameras.py). A frame 04 gave only an interpolated pose is rendered from it, one with no
pose (world_to_camera null) from the nearest registered frame's camera; both are left out
of training.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from ..errors import DshgsError
from ..gaussians4d.slicing import frame_times
from ..train.cameras import Normalization, load_cameras, read_normalization
from ..artifacts import read_points
from ..train.inputs import as_float_image, dynamic_mask, load_frames


@dataclass
class DynamicScene:
    """All F frames at width x height (the training size).

    images [F,H,W,3] uint8 (float32 in [0,1] also works; `image(i)` gives float32 either way:
    a 600-frame clip at 480x270 is 233 MB as bytes, 933 MB as floats); masks [F,H,W] bool (dynamic; a low-res pixel is
    dynamic when any of its full-size pixels is); viewmats [F,4,4] float32 normalised
    world_to_camera; registered [F] bool; K [3,3] for width x height; times [F];
    full_width/full_height and full_K: the frames' own size.
    """
    images: Tensor
    masks: Tensor
    viewmats: Tensor
    registered: Tensor
    K: Tensor
    width: int
    height: int
    full_width: int
    full_height: int
    full_K: Tensor
    times: Tensor
    norm: Normalization
    sfm_xyz: np.ndarray | None = None  # [M,3] normalised
    sfm_rgb: np.ndarray | None = None  # [M,3] uint8
    background: Tensor = field(default_factory=lambda: torch.zeros(3))  # behind every Gaussian
    rigid_labels: Tensor | None = None  # [F,H,W] int16: k + 1 on rigid mover k (dynamic/rigid_init.py)

    @property
    def n_frames(self) -> int:
        return int(self.images.shape[0])

    def image(self, i: int) -> Tensor:
        """Frame i, float32 [H,W,3] in [0,1]."""
        return as_float_image(self.images[i])

    def train_ids(self) -> list[int]:
        return [i for i in range(self.n_frames) if bool(self.registered[i])]

    def K_at(self, width: int, height: int) -> Tensor:
        S = torch.tensor([[width / self.full_width, 0, 0], [0, height / self.full_height, 0],
                          [0, 0, 1]], dtype=self.full_K.dtype)
        return S @ self.full_K


def training_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    """(w, h) with the longer side at most max_side (0 = full size), aspect kept."""
    if max_side <= 0 or max(width, height) <= max_side:
        return width, height
    s = max_side / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def load_scene(frames: list[Path], mask_dir: Path | None, sfm_dir: Path,
               max_side: int = 0, normalization: dict | None = None,
               cameras_json: Path | None = None) -> DynamicScene:
    """Frames (ctx.frames), 03's masks/ folder (or None: nothing marked dynamic) and the
    04_sfm folder (cameras.json, normalization.json, optional sparse/). `normalization`
    ({"center", "scale"}) overrides 04's normalization.json (the one 05 trained in);
    `cameras_json` 04's cameras.json (05's, with the poses it refined)."""
    sfm_dir = Path(sfm_dir)
    n = len(frames)
    if n == 0:
        raise DshgsError("source has no frames; re-run the source step")
    if normalization is not None:
        norm = Normalization(np.asarray(normalization["center"], np.float64).reshape(3),
                             float(normalization["scale"]))
    else:
        norm = read_normalization(sfm_dir / "normalization.json")
    cameras_json = Path(cameras_json) if cameras_json is not None else sfm_dir / "cameras.json"
    posed = load_cameras(cameras_json, norm, n, interpolated=True)
    cams = posed.trainable()
    first = cv2.imread(str(frames[0]))
    if first is None:
        raise DshgsError(f"{frames[0]}: cannot be read; re-run the source step")
    if first.shape[1] != cams.full_width or first.shape[0] != cams.full_height:
        raise DshgsError(f"{cameras_json} is {cams.full_width}x{cams.full_height} but "
                         f"frames are {first.shape[1]}x{first.shape[0]}; re-run 04_sfm on this source")
    w, h = training_size(cams.full_width, cams.full_height, max_side)
    images = load_frames(frames, list(range(n)), w, h)
    masks = []
    for i in range(n):
        m = dynamic_mask(mask_dir, i, (cams.full_width, cams.full_height)).astype(np.float32)
        if m.shape != (h, w):
            m = cv2.resize(m, (w, h), interpolation=cv2.INTER_AREA)
        masks.append(torch.from_numpy(m > 0))
    # every frame gets a camera: its own, its interpolated one (04's pose_source; rendered,
    # not trained on), or else the nearest registered one
    reg_ids = np.asarray(cams.frame_ids)
    where = {i: k for k, i in enumerate(posed.frame_ids)}
    viewmats = torch.zeros(n, 4, 4)
    for i in range(n):
        viewmats[i] = posed.viewmats[where[i]] if i in where else cams.viewmats[int(np.argmin(np.abs(reg_ids - i)))]
    registered = torch.zeros(n, dtype=torch.bool)
    registered[reg_ids] = True
    full_K = cams.Ks[0].clone()
    S = torch.tensor([[w / cams.full_width, 0, 0], [0, h / cams.full_height, 0], [0, 0, 1]])
    xyz = rgb = None
    if (sfm_dir / "sparse").is_dir():
        try:
            pts, rgb = read_points(sfm_dir / "sparse")
            xyz = norm.apply(pts) if len(pts) else None
            rgb = rgb if len(pts) else None
        except DshgsError:
            xyz = rgb = None
    return DynamicScene(images, torch.stack(masks), viewmats, registered, S @ full_K, w, h,
                        cams.full_width, cams.full_height, full_K, frame_times(n), norm,
                        xyz, rgb)
