"""Between pycolmap reconstructions and plain arrays: poses, points, reprojection errors.

Poses are `world_to_camera` [4,4] float64 in OpenCV axes (COLMAP's cam_from_world is
already OpenCV: x right, y down, z forward). Pixels follow COLMAP's convention.
"""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pycolmap



def world_to_camera_of(image: pycolmap.Image) -> np.ndarray:
    """[4,4] world_to_camera of a registered image."""
    T = np.eye(4)
    T[:3, :] = image.cam_from_world().matrix()
    return T


def poses_by_name(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """world_to_camera [4,4] of every registered image, by image name."""
    return {im.name: world_to_camera_of(im) for im in rec.images.values() if im.has_pose}


def reconstruction_with_poses(database: Path, camera: pycolmap.Camera,
                              world_to_camera: dict[str, np.ndarray]) -> pycolmap.Reconstruction:
    """A point-less reconstruction holding the database's images, with `camera` as the one
    shared camera; images named in `world_to_camera` are registered with that pose."""
    rec = pycolmap.Reconstruction()
    db = pycolmap.Database.open(str(database))
    try:
        cams = db.read_all_cameras()
        assert len(cams) == 1, "extraction makes one shared camera"
        cam = copy.copy(camera)
        cam.camera_id = cams[0].camera_id
        rec.add_camera(cam)
        for rig in db.read_all_rigs():
            rec.add_rig(rig)
        for frame in db.read_all_frames():
            rec.add_frame(frame)
        for image in db.read_all_images():
            rec.add_image(image)
    finally:
        db.close()
    for image in rec.images.values():
        T = world_to_camera.get(image.name)
        if T is None:
            continue
        frame = rec.frame(image.frame_id)
        frame.set_cam_from_world(image.camera_id, pycolmap.Rigid3d(np.asarray(T, np.float64)[:3, :]))
        rec.register_frame(image.frame_id)
    return rec


def observation_errors(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """Per registered image name, the reprojection error (pixels) of each observation [n]."""
    out = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        obs = image.get_observation_points2D()
        if len(obs) == 0:
            out[image.name] = np.zeros(0)
            continue
        xy = np.array([p.xy for p in obs], np.float64)
        X = np.array([rec.points3D[p.point3D_id].xyz for p in obs], np.float64)
        T = world_to_camera_of(image)
        cam_pts = X @ T[:3, :3].T + T[:3, 3]
        proj = image.camera.img_from_cam(cam_pts, check_cheirality=False)
        out[image.name] = np.linalg.norm(proj - xy, axis=1)
    return out


def _stats(errors: np.ndarray) -> dict:
    if errors.size == 0:
        return {"mean": None, "median": None, "p90": None, "max": None}
    return {"mean": float(errors.mean()), "median": float(np.median(errors)),
            "p90": float(np.percentile(errors, 90)), "max": float(errors.max())}


def reprojection_report(rec: pycolmap.Reconstruction) -> tuple[dict, dict[str, dict]]:
    """(whole-model stats, per-image stats) of the reprojection error in pixels.

    Whole model: mean/median/p90/max over all observations, num_points,
    num_observations, mean_track_length. Per image: observations and mean/median error.
    """
    per_image = observation_errors(rec)
    all_err = np.concatenate(list(per_image.values())) if per_image else np.zeros(0)
    summary = {"reprojection_error_px": _stats(all_err), "num_points": int(rec.num_points3D()),
               "num_observations": int(all_err.size),
               "mean_track_length": float(all_err.size / max(rec.num_points3D(), 1))}
    images = {name: {"observations": int(e.size),
                     "reprojection_error_px_mean": float(e.mean()) if e.size else None,
                     "reprojection_error_px_median": float(np.median(e)) if e.size else None}
              for name, e in per_image.items()}
    return summary, images


def solve_bundle_adjustment(rec: pycolmap.Reconstruction, options: pycolmap.BundleAdjustmentOptions) -> None:
    """Bundle adjustment of `rec` in place over every posed image, the gauge fixed by two
    cameras (a free gauge left every step singular on long clips: verified.py)."""
    config = pycolmap.BundleAdjustmentConfig()
    for image in rec.images.values():
        if image.has_pose:
            config.add_image(image.image_id)
    if len(config.images) >= 2:
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
