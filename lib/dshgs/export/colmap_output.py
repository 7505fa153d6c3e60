"""colmap/ as a COLMAP project other tools take as is: the reference 3DGS `train.py -s
DIR/colmap` (PINHOLE / SIMPLE_PINHOLE only) and nerfstudio's COLMAP loader.

    colmap/cameras.bin ...         04's model, unchanged (the flat layout of older exports)
    colmap/sparse/0/{cameras,images,points3D}.bin   the model with a PINHOLE camera
    colmap/images/00000.png        the registered frames, undistorted to that camera
    colmap/masks/00000.png         the same frames' masks in the COLMAP/nerfstudio sense:
                                   255 = use the pixel (static), 0 = ignore it (dynamic;
                                   the inverse of masks/), undistorted the same way

A model whose camera has distortion (SIMPLE_RADIAL, OPENCV, ...) goes through COLMAP's
own undistorter (`pycolmap.undistort_images`): images resampled bilinearly to the PINHOLE
camera COLMAP picks, keypoints and intrinsics moved with them, poses and points
unchanged. The masks follow the same pixel mapping, computed from the two cameras
(`cam_from_img` of the PINHOLE one, `img_from_cam` of the distorted one, COLMAP pixel
centres at +0.5), with nearest-neighbour sampling so they stay 0/255. A model that is
already PINHOLE / SIMPLE_PINHOLE is written as it is and its frames are copied.
"""
from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from .. import io

log = logging.getLogger("dshgs.export")
PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


# models whose parameters start with (f, cx, cy) / (fx, fy, cx, cy), the rest distortion
_F_FIRST = {"SIMPLE_RADIAL": "SIMPLE_PINHOLE", "RADIAL": "SIMPLE_PINHOLE", "SIMPLE_RADIAL_FISHEYE": None,
            "OPENCV": "PINHOLE", "FULL_OPENCV": "PINHOLE"}


def as_pinhole(rec) -> int:
    """Give every camera of `rec` whose distortion is exactly zero its pinhole model (in
    place); returns how many changed. Why: COLMAP's undistorter leaves such a camera as it
    is (a rotation-only clip's SIMPLE_RADIAL with k = 0), and the reference 3DGS and
    nerfstudio take PINHOLE / SIMPLE_PINHOLE only."""
    import pycolmap

    changed = 0
    for cam in rec.cameras.values():
        target = _F_FIRST.get(cam.model.name)
        if target is None:
            continue
        n = 3 if target == "SIMPLE_PINHOLE" else 4
        p = [float(v) for v in cam.params]
        if any(v != 0.0 for v in p[n:]):
            continue
        cam.model = getattr(pycolmap.CameraModelId, target)
        cam.params = p[:n]
        changed += 1
    return changed


def write_colmap_project(dest: Path, sparse: Path, frames_dir: Path, masks_dir: Path | None,
                         poses: dict[str, np.ndarray] | None = None) -> dict:
    """Write dest/sparse/0, dest/images, dest/masks (see the module docstring).

    sparse: 04's binary model; frames_dir: the ingested frames its image names refer to;
    masks_dir: 03's dynamic masks (255 = dynamic) or None (nothing masked); poses: image
    name -> world_to_camera [4,4] that replaces the model's (05's refined cameras), so the
    project agrees with the exported cameras.json and the Gaussians.
    Returns {"model", "undistorted", "images", "camera": {...}} or {"skipped": why}.
    """
    import pycolmap

    rec = pycolmap.Reconstruction(str(sparse))
    reg = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not reg:
        return {"skipped": "04_sfm's model has no registered image"}
    missing = [im.name for im in reg if not (Path(frames_dir) / im.name).is_file()]
    if missing:
        return {"skipped": f"frames {missing[:3]} of 04's model are not in the ingested source"}
    dest = Path(dest)
    (dest / "sparse" / "0").mkdir(parents=True, exist_ok=True)
    original = {c.camera_id: c for c in rec.cameras.values()}
    distorted = any(c.model.name not in PINHOLE_MODELS for c in original.values())
    if distorted:
        from ..sfm.colmap import quiet

        with tempfile.TemporaryDirectory(prefix="dshgs-undistort-", dir=dest) as tmp, quiet():
            pycolmap.undistort_images(output_path=tmp, input_path=str(sparse), image_path=str(frames_dir),
                                      image_names=[im.name for im in reg], output_type="COLMAP")
            shutil.move(str(Path(tmp) / "images"), str(dest / "images"))
            out_rec = pycolmap.Reconstruction(str(Path(tmp) / "sparse"))
    else:
        (dest / "images").mkdir(exist_ok=True)
        for im in reg:
            shutil.copy2(Path(frames_dir) / im.name, dest / "images" / im.name)
        out_rec = rec
    as_pinhole(out_rec)
    replaced = 0
    for im in out_rec.images.values():
        T = (poses or {}).get(im.name)
        if T is not None and im.has_pose:
            out_rec.frame(im.frame_id).set_cam_from_world(im.camera_id,
                                                          pycolmap.Rigid3d(np.asarray(T, np.float64)[:3, :]))
            replaced += 1
    out_rec.write(str(dest / "sparse" / "0"))
    new = {c.camera_id: c for c in out_rec.cameras.values()}
    (dest / "masks").mkdir(exist_ok=True)
    maps = {}
    for im in reg:
        cid = im.camera_id
        if distorted and cid not in maps:
            maps[cid] = undistortion_map(original[cid], new[cid])
        keep = ~_dynamic_mask(masks_dir, im.name, original[cid])
        if distorted:
            mx, my = maps[cid]
            keep = cv2.remap(keep.astype(np.uint8), mx, my, cv2.INTER_NEAREST,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
        io.write_mask(dest / "masks" / im.name, keep)
    cam = next(iter(new.values()))
    return {"model": cam.model.name, "undistorted": distorted, "images": len(reg), "poses_refined": replaced,
            "source_model": next(iter(original.values())).model.name,
            "camera": {"width": int(cam.width), "height": int(cam.height),
                       "params": [float(v) for v in cam.params]}}


def undistortion_map(distorted, pinhole) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps (float32 [H,W] each) that sample an image of camera `distorted` at
    every pixel of camera `pinhole` (pycolmap Cameras, COLMAP pixel convention)."""
    w, h = int(pinhole.width), int(pinhole.height)
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float64) + 0.5, np.arange(h, dtype=np.float64) + 0.5)
    rays = pinhole.cam_from_img(np.stack([jj.ravel(), ii.ravel()], 1))
    uv = distorted.img_from_cam(np.concatenate([rays, np.ones((len(rays), 1))], 1), check_cheirality=False)
    uv = np.asarray(uv, np.float64).reshape(h, w, 2) - 0.5  # remap samples at pixel indices
    return uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32)


def _dynamic_mask(masks_dir: Path | None, name: str, camera) -> np.ndarray:
    """03's dynamic mask (bool [H,W]) of image `name`; all False when there is none."""
    shape = (int(camera.height), int(camera.width))
    path = Path(masks_dir) / name if masks_dir is not None else None
    if path is None or not path.is_file():
        return np.zeros(shape, bool)
    m = io.read_mask(path)
    if m.shape != shape:
        m = cv2.resize(m.astype(np.uint8), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST) > 0
    return m
