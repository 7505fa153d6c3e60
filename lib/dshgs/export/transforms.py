"""transforms.json in nerfstudio's format, for the undistorted COLMAP project of the export
(colmap/images, colmap/masks, colmap/sparse/0), so `ns-train splatfacto --data DIR` (and any
tool that reads nerfstudio / instant-ngp transforms) takes the export as is.

    {"camera_model": "PINHOLE", "fl_x", "fl_y", "cx", "cy", "w", "h",
     "k1": 0, "k2": 0, "p1": 0, "p2": 0,
     "frames": [{"file_path": "colmap/images/00000.png", "mask_path": "colmap/masks/00000.png",
                 "transform_matrix": [[4x4]], "colmap_im_id": 1}, ...],
     "applied_transform": [[3x4 identity]], "ply_file_path": "colmap/sparse_pc.ply"}

transform_matrix is camera-to-world with OpenGL/Blender camera axes (x right, y up,
z back), nerfstudio's convention: inv(world_to_camera) with its y and z columns negated.
The world is our world (cameras.json, static.ply), not re-oriented: applied_transform
is the identity. Masks: 255 = use the pixel, 0 = ignore (the dynamic pixels). Only
registered frames are listed. cx, cy are in COLMAP's pixel convention, which is
nerfstudio's too.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import io

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def camera_to_world_gl(world_to_camera: np.ndarray) -> np.ndarray:
    """nerfstudio's transform_matrix [4,4] of an OpenCV world_to_camera [4,4]."""
    return np.linalg.inv(np.asarray(world_to_camera, np.float64)) @ OPENCV_TO_OPENGL


def write_transforms(out: Path, colmap_dir: Path) -> dict:
    """out/transforms.json (+ colmap_dir/sparse_pc.ply, nerfstudio's point cloud) from the
    project in colmap_dir; returns the JSON dict."""
    import pycolmap

    from ..sfm.colmap_model import world_to_camera_of

    rec = pycolmap.Reconstruction(str(Path(colmap_dir) / "sparse" / "0"))
    cams = list(rec.cameras.values())
    assert len(cams) == 1 and cams[0].model.name in ("PINHOLE", "SIMPLE_PINHOLE"), cams
    cam = cams[0]
    K = cam.calibration_matrix()
    rel = Path(colmap_dir).relative_to(out)
    frames = []
    for im in sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name):
        frames.append({"file_path": str(rel / "images" / im.name),
                       "mask_path": str(rel / "masks" / im.name),
                       "transform_matrix": camera_to_world_gl(world_to_camera_of(im)).tolist(),
                       "colmap_im_id": int(im.image_id)})
    d = {"camera_model": "PINHOLE", "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]),
         "cx": float(K[0, 2]), "cy": float(K[1, 2]), "w": int(cam.width), "h": int(cam.height),
         "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames,
         "applied_transform": np.eye(4)[:3].tolist()}
    xyz, rgb = io.colmap_points(rec)
    if len(xyz):
        _write_points_ply(Path(colmap_dir) / "sparse_pc.ply", xyz, rgb)
        d["ply_file_path"] = str(rel / "sparse_pc.ply")
    io.write_json(Path(out) / "transforms.json", d)
    return d


def _write_points_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """The point cloud as nerfstudio's sparse_pc.ply: x y z (float) red green blue (uchar)."""
    rec = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                    ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for i, k in enumerate("xyz"):
        rec[k] = xyz[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        rec[k] = rgb[:, i]
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with io.atomic_write(path) as tmp:
        Path(tmp).write_bytes(head.encode("ascii") + rec.tobytes())
