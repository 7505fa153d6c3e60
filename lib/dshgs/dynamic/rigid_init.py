"""Stage 06's rigid movers from 04's verdict: which pixels each rigid object covers, its pose
track in the normalised frame, and its first Gaussians in its own frame.

04's `rigid.json` (docs/formats.md) names the objects the rigidity fit found rigid (stage 01's
instance ids), their object_to_world per frame and their triangulated points, in the model
frame of cameras.json. Here:
- labels [F,H,W] int16 at the training size: k + 1 where rigid object k is (its 01 instance
  inside the final dynamic mask), else 0; the 4D layer starts on the dynamic pixels left;
- the poses in the normalised frame: x_n = (x - c) s, so R stays, T_n = (T - c) s and the
  object's own coordinates scale by s;
- one Gaussian per sampled object pixel of every posed frame, at the depth of the object's
  own points projected nearest to it in that frame (the lower quartile of the 8 nearest: its
  far side projects there too; the fitted surface, not the static depth behind it), carried into the object's frame by the inverse pose. Each frame adds its
  view of the object; where poses are right the views agree and the optimiser only sharpens.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from .. import artifacts
from ..gaussians4d.rigid import RigidLayer
from .training_views import DynamicScene


def read_rigid(sfm_dir: Path | None) -> list[dict]:
    """The rigid objects of 04's rigid.json (verdict rigid, with a pose track and points;
    artifacts.read_rigid); [] when 04 wrote none (an artifact from before the rigidity fit)."""
    if sfm_dir is None or not (Path(sfm_dir) / "rigid.json").is_file():
        return []
    return [o for o in artifacts.read_rigid(Path(sfm_dir))["objects"] if o.get("verdict") == "rigid"
            and o.get("object_to_world") is not None and o.get("points") is not None and len(o["points"])]


def object_labels(objects: list[dict], id_maps: list[np.ndarray], scene: DynamicScene,
                  present: torch.Tensor) -> np.ndarray:
    """int16 [F,H,W]: k + 1 on rigid object k's pixels (its instance id inside the dynamic mask)
    in the frames it is posed in (`present` [O,F], poses_normalised's); elsewhere its pixels
    are the 4D layer's (DAVIS car-shadow's car has no pose in 3 of 40 frames, outside its first
    and last fit: labelled there they were drawn by nothing, 14 dB on their movers)."""
    F, H, W = scene.n_frames, scene.height, scene.width
    labels = np.zeros((F, H, W), np.int16)
    for i in range(min(F, len(id_maps))):
        ids = id_maps[i]
        if ids.shape != (H, W):
            ids = cv2.resize(ids.astype(np.float32), (W, H), interpolation=cv2.INTER_NEAREST).astype(np.int64)
        dyn = scene.masks[i].numpy()
        for k, o in enumerate(objects):
            if bool(present[k, i]):
                labels[i][(ids == int(o["object_id"])) & dyn] = k + 1
    return labels


def poses_normalised(objects: list[dict], scene: DynamicScene) -> tuple[torch.Tensor, torch.Tensor]:
    """(object_to_world [O,F,4,4] float64 in the normalised frame, present [O,F] bool)."""
    F = scene.n_frames
    c, s = scene.norm.center, scene.norm.scale
    P = np.tile(np.eye(4), (len(objects), F, 1, 1))
    present = np.zeros((len(objects), F), bool)
    for k, o in enumerate(objects):
        for f, T in enumerate(o["object_to_world"][:F]):
            if T is None:
                continue
            T = np.asarray(T, np.float64)
            P[k, f, :3, :3] = T[:3, :3]
            P[k, f, :3, 3] = (T[:3, 3] - c) * s
            present[k, f] = bool(scene.registered[f])
    return torch.from_numpy(P), torch.from_numpy(present)


def initial_rigid(objects: list[dict], labels: np.ndarray, scene: DynamicScene, P: torch.Tensor,
                  present: torch.Tensor, points_per_frame: int, pixels_per_point: float, opacity: float,
                  sh_degree: int, time_degree: int = 0, seed: int = 0) -> RigidLayer:
    """The first Gaussians of every rigid object (module docstring); P [O,F,4,4] and present
    [O,F] from poses_normalised."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    K = scene.K.numpy().astype(np.float64)
    f_mean = 0.5 * (K[0, 0] + K[1, 1])
    xyz, obj, rgb, spacing = [], [], [], []
    for k, o in enumerate(objects):
        X = np.asarray(o["points"], np.float64).reshape(-1, 3) * scene.norm.scale  # object frame
        for f in range(scene.n_frames):
            rows, cols = np.nonzero(labels[f] == k + 1)
            if not bool(present[k, f]) or len(rows) == 0:
                continue
            V = scene.viewmats[f].numpy().astype(np.float64)
            M = V @ P[k, f].numpy()                                  # object -> camera
            Xc = X @ M[:3, :3].T + M[:3, 3]
            front = Xc[:, 2] > 1e-6
            if front.sum() < 3:
                continue
            uv = Xc[front, :2] / Xc[front, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            n = int(min(points_per_frame, max(1, round(len(rows) / pixels_per_point)), len(rows)))
            pick = rng.choice(len(rows), size=n, replace=False)
            u, v = cols[pick] + rng.random(n), rows[pick] + rng.random(n)
            # the object's far side projects here too: of the 8 nearest points, the nearer ones
            _, near = cKDTree(uv).query(np.stack([u, v], 1), k=min(8, len(uv)))
            z = np.percentile(Xc[front, 2][np.asarray(near).reshape(n, -1)], 25, axis=1)
            cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
            inv = np.linalg.inv(M)
            xyz.append(cam @ inv[:3, :3].T + inv[:3, 3])
            obj.append(np.full(n, k))
            rgb.append(scene.image(f).numpy()[rows[pick], cols[pick]])
            spacing.append(z / f_mean * np.sqrt(len(rows) / n))
    if not xyz:
        return RigidLayer.empty(scene.n_frames, sh_degree, time_degree)
    t = lambda a: torch.from_numpy(np.concatenate(a))  # noqa: E731
    return RigidLayer.from_points([int(o["object_id"]) for o in objects], P.float(), present, t(xyz).float(),
                                  t(obj), t(rgb).float(), t(spacing).float(), opacity, sh_degree, time_degree)
