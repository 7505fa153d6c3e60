"""Stage 05's inputs made from ground truth, for tests and benchmarks that must not depend
on stages 03/04: a scene folder (what `dshgs synth` writes: frames/, masks/, depth/,
cameras.json) becomes an ingested `source/`, a `03_classify/`-like folder of masks and a
`04_sfm/`-like folder (cameras.json, normalization.json, sparse/ with points
back-projected from the ground-truth depth, coloured by the frame).
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from .. import io


def source_from_scene(scene: Path, out: Path) -> Path:
    """out/frames/*.png (copied) and out/camera.json (K known, no poses: GT is never there)."""
    scene, out = Path(scene), Path(out)
    cams = io.read_json(scene / "cameras.json")
    (out / "frames").mkdir(parents=True, exist_ok=True)
    for f in sorted((scene / "frames").glob("*.png")):
        shutil.copy2(f, out / "frames" / f.name)
    io.write_json(out / "camera.json", {"width": cams["width"], "height": cams["height"],
                                        "fps": cams.get("fps", 10.0), "K": cams["K"],
                                        "K_source": "source", "world_to_camera": None})
    return out


def masks_from_scene(scene: Path, out: Path) -> Path:
    """out/masks/*.png: the ground-truth dynamic masks, as 03_classify would write them."""
    scene, out = Path(scene), Path(out)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    for f in sorted((scene / "masks").glob("*.png")):
        shutil.copy2(f, out / "masks" / f.name)
    return out


def backproject(depth: np.ndarray, K: np.ndarray, world_to_camera: np.ndarray,
                pixels: np.ndarray) -> np.ndarray:
    """World points [M,3] of integer pixels [M,2] (col, row) at z-depth `depth` [H,W]
    (measured at pixel centres, COLMAP convention: centre = index + 0.5)."""
    u = pixels[:, 0] + 0.5
    v = pixels[:, 1] + 0.5
    z = depth[pixels[:, 1], pixels[:, 0]].astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    T = np.linalg.inv(np.asarray(world_to_camera, np.float64))
    return cam @ T[:3, :3].T + T[:3, 3]


def write_points_model(path: Path, xyz: np.ndarray, rgb: np.ndarray, width: int, height: int,
                       K: np.ndarray) -> None:
    """A COLMAP binary model holding one PINHOLE camera and the points (no images, no tracks)."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    rec.add_camera(pycolmap.Camera(model="PINHOLE", width=int(width), height=int(height),
                                   params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=1))
    for p, c in zip(np.asarray(xyz, np.float64), np.asarray(rgb, np.uint8)):
        rec.add_point3D(p, pycolmap.Track(), c)
    io.write_colmap(path, rec)


def sfm_from_scene(scene: Path, out: Path, n_points: int = 4000, seed: int = 0,
                   static_only: bool = True, depth_noise: float = 0.0) -> Path:
    """out/cameras.json (GT), out/normalization.json, out/sparse/ from the GT depth maps.

    n_points pixels are drawn uniformly over all frames (static pixels only when
    `static_only` and masks/ exists: a real SfM with masked features sees no movers);
    depth_noise is a relative z perturbation (0.01 = 1%), to look more like SfM.
    """
    from ..geometry.normalization import scene_normalization

    scene, out = Path(scene), Path(out)
    cams = io.read_json(scene / "cameras.json")
    K = np.asarray(cams["K"], np.float64)
    W, H = int(cams["width"]), int(cams["height"])
    frames = cams["frames"]
    rng = np.random.default_rng(seed)
    per = np.bincount(rng.integers(0, len(frames), n_points), minlength=len(frames))
    xyz, rgb = [], []
    for i, f in enumerate(frames):
        if per[i] == 0 or f.get("world_to_camera") is None:
            continue
        depth = np.load(scene / "depth" / f"{i:05d}.npy")
        ok = np.isfinite(depth) & (depth > 0)
        mask_file = scene / "masks" / f"{i:05d}.png"
        if static_only and mask_file.is_file():
            ok &= ~io.read_mask(mask_file)
        rows, cols = np.nonzero(ok)
        pick = rng.choice(len(rows), size=min(per[i], len(rows)), replace=False)
        pix = np.stack([cols[pick], rows[pick]], 1)
        if depth_noise > 0:
            depth = depth * (1.0 + depth_noise * rng.standard_normal(depth.shape)).astype(depth.dtype)
        xyz.append(backproject(depth, K, f["world_to_camera"], pix))
        rgb.append(io.read_image(scene / f["file"])[pix[:, 1], pix[:, 0]])
    xyz, rgb = np.concatenate(xyz), np.concatenate(rgb)
    out.mkdir(parents=True, exist_ok=True)
    io.write_json(out / "cameras.json", cams)
    centers = np.array([np.linalg.inv(np.asarray(f["world_to_camera"]))[:3, 3]
                        for f in frames if f.get("world_to_camera") is not None])
    io.write_json(out / "normalization.json", scene_normalization(centers, xyz))
    write_points_model(out / "sparse", xyz, rgb, W, H, K)
    return out


def inside_moving_boxes(points: np.ndarray, scene_json: Path, shrink: float = 0.85) -> np.ndarray:
    """bool [M]: world points [M,3] inside any pose of any moving box of a synth scene
    (its swept volume), each box shrunk to `shrink` of its half extents so that the static
    surfaces it touches (the ground under it) do not count."""
    d = io.read_json(scene_json)
    pts = np.asarray(points, np.float64)
    inside = np.zeros(len(pts), bool)
    for box in d["boxes"]:
        if not box["moving"]:
            continue
        poses = np.asarray(box["object_to_world"], np.float64)
        halves = np.asarray(box.get("half_extents_per_frame", [box["half_extents"]] * len(poses)), np.float64)
        for T, half in zip(poses, halves * shrink):
            Ti = np.linalg.inv(T)
            local = pts @ Ti[:3, :3].T + Ti[:3, 3]
            inside |= np.all(np.abs(local) <= half, axis=1)
    return inside


def swept_volume(scene_json: Path, shrink: float = 0.85, samples: int = 200_000,
                 seed: int = 0) -> float:
    """Volume (world units^3) of the union of the shrunk moving-box poses (Monte Carlo)."""
    d = io.read_json(scene_json)
    corners = []
    for box in d["boxes"]:
        if not box["moving"]:
            continue
        poses = np.asarray(box["object_to_world"], np.float64)
        halves = np.asarray(box.get("half_extents_per_frame", [box["half_extents"]] * len(poses))) * shrink
        for T, half in zip(poses, halves):
            c = np.array(np.meshgrid(*[[-h, h] for h in half])).reshape(3, -1).T
            corners.append(c @ T[:3, :3].T + T[:3, 3])
    if not corners:
        return 0.0
    corners = np.concatenate(corners)
    lo, hi = corners.min(0), corners.max(0)
    pts = np.random.default_rng(seed).uniform(lo, hi, (samples, 3))
    return float(np.prod(hi - lo) * inside_moving_boxes(pts, scene_json, shrink).mean())
