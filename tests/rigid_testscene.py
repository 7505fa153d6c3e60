"""Stage 06 inputs of the synth `rigidbox` scene with a rigid mover: tests/dynamic_testscene.py's
ground-truth inputs plus 01_sam2's instance ids (perfect instances) and 04's rigid.json for
the cart, its pose track the ground truth (optionally perturbed) and its points sampled on its
faces, as 04's rigidity fit writes them (docs/formats.md)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dshgs import io
from dshgs.synth import build_scene
from dshgs.synth.matches import instance_maps, mover_ids
from dshgs.train.pose_opt import axis_angle_to_matrix

from dynamic_testscene import make_inputs


def box_points(half: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniformly on the faces of a box of half extents `half` (object frame)."""
    axis = rng.integers(0, 3, n)
    X = rng.uniform(-1, 1, (n, 3))
    X[np.arange(n), axis] = rng.choice([-1.0, 1.0], n)
    return X * half


def perturbed(poses: np.ndarray, rot_deg: float, trans: float, rng: np.random.Generator) -> np.ndarray:
    """object_to_world [F,4,4] with a random rotation of rot_deg and a shift of `trans` per frame
    (frame 0 kept)."""
    import torch

    out = poses.copy()
    for f in range(1, len(poses)):
        w = rng.normal(size=3)
        w *= np.radians(rot_deg) / np.linalg.norm(w)
        R = axis_angle_to_matrix(torch.tensor(w)).numpy()
        d = rng.normal(size=3)
        out[f, :3, :3] = R @ poses[f, :3, :3]
        out[f, :3, 3] = poses[f, :3, 3] + trans * d / np.linalg.norm(d)
    return out


def make_rigid_inputs(root: Path, frames: int = 12, size=(160, 90), rot_deg: float = 0.0, trans: float = 0.0,
                      finetune_iters: int = 150, seed: int = 0) -> dict:
    inputs = make_inputs(root, "rigidbox", frames=frames, size=size, pixel_stride=3, finetune_iters=finetune_iters,
                         seed=seed)
    spec = build_scene("rigidbox", frames=frames, size=size, seed=seed)
    sam = Path(root) / "01_sam2"
    (sam / "masks").mkdir(parents=True)
    for f, ids in enumerate(instance_maps(spec)):
        io.write_exr(sam / "masks" / f"{f:05d}.exr", {"id": ids.astype(np.uint32)})
    rng = np.random.default_rng(seed)
    cart = spec.movers[0]
    gt = np.stack([cart.pose(f) for f in range(frames)])
    poses = perturbed(gt, rot_deg, trans, rng) if (rot_deg or trans) else gt
    objects = [{"object_id": int(mover_ids(spec)[0]), "verdict": "rigid", "why": "test: ground truth",
                "model": "planar", "residual_px": 0.0, "ratio": 0.0, "tracks": 0, "scale": 1.0,
                "frames": list(range(frames)), "object_to_world": poses.tolist(),
                "points": box_points(cart.half, 1500, rng).tolist()},
               {"object_id": int(mover_ids(spec)[1]), "verdict": "non-rigid", "why": "test", "model": None,
                "residual_px": None, "ratio": None, "tracks": 0, "scale": None, "frames": [],
                "object_to_world": None, "points": None}]
    io.write_json(Path(inputs["04_sfm"]) / "rigid.json",
                  {"format": 1, "frame": "model", "n_frames": frames, "noise_px": 0.0, "ground": None,
                   "seconds": 0.0, "objects": objects})
    return {**inputs, "01_sam2": sam, "gt_poses": gt, "spec": spec}
