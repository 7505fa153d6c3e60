"""Every frame gets a camera: frames the mapper did not see (frame_select.py) or did not
register are registered to the finished model afterwards; what still fails gets a pose
interpolated in time, and cameras.json says which is which ("pose_source").

    done = register_remaining(database, rec, names, p)   # names newly registered
    poses, sources = complete_poses(world_to_camera, registered_names, names)

Registration is COLMAP's own (IncrementalMapper.register_next_image): the frame's features
matched to registered frames give 2D-3D correspondences with their triangulated points,
an absolute pose by LO-RANSAC (P3P) and non-linear refinement, the shared camera kept fixed
(one frame must not move the intrinsics every other frame uses); its new observations are
added and its other matches triangulated, so the next left-out frame finds more points.
An interpolated pose (no registration possible: too few 2D-3D inliers) takes the rotation
by SLERP and the centre linearly between the nearest real poses before and after it in
time (the nearest one's pose at either end of the clip).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from .colmap import quiet

POSE_SOURCES = ("sfm", "registered", "interpolated")
MIN_NUM_MATCHES = 15  # a pair with fewer verified matches gives no correspondences (COLMAP's default)


def register_remaining(database: Path, rec: pycolmap.Reconstruction, names: list[str], p,
                       passes: int = 2) -> list[str]:
    """Register, in time order, every frame of `names` that has no pose in `rec` (in place),
    `passes` times over (a frame may only connect through one registered in this pass).
    Returns the names registered here."""
    by_name = {im.name: im.image_id for im in rec.images.values()}
    todo = [nm for nm in names if nm in by_name and not rec.images[by_name[nm]].has_pose]
    # images the model lacks (COLMAP drops images without matches from the mapping) are
    # added by begin_reconstruction from the database cache
    todo += [nm for nm in names if nm not in by_name]
    if not todo:
        return []
    opts = pycolmap.IncrementalMapperOptions()
    opts.abs_pose_refine_focal_length = False
    opts.abs_pose_refine_extra_params = False
    opts.num_threads = p.num_threads
    opts.random_seed = p.seed
    tri = pycolmap.IncrementalTriangulatorOptions()
    tri.random_seed = p.seed
    done: list[str] = []
    with quiet():
        db = pycolmap.Database.open(str(database))
        try:
            cache_opts = pycolmap.DatabaseCacheOptions()
            cache_opts.min_num_matches = MIN_NUM_MATCHES
            cache = pycolmap.DatabaseCache.create(db, cache_opts)
        finally:
            db.close()
        mapper = pycolmap.IncrementalMapper(cache)
        mapper.begin_reconstruction(rec)
        by_name = {im.name: im.image_id for im in rec.images.values()}
        order = {nm: k for k, nm in enumerate(names)}
        todo = sorted({nm for nm in todo if nm in by_name}, key=order.get)
        for _ in range(passes):
            left = []
            for nm in todo:
                image_id = by_name[nm]
                if mapper.register_next_image(opts, image_id):
                    mapper.triangulate_image(tri, image_id)
                    done.append(nm)
                else:
                    left.append(nm)
            if len(left) == len(todo):
                break
            todo = left
        mapper.end_reconstruction(False)
    return sorted(done, key=order.get)


def _slerp(R0: np.ndarray, R1: np.ndarray, a: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation, Slerp

    return Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([R0, R1])))([a]).as_matrix()[0]


def interpolate_pose(Ta: np.ndarray, Tb: np.ndarray, a: float) -> np.ndarray:
    """world_to_camera [4,4] a fraction `a` of the way from Ta to Tb: rotation by SLERP,
    camera centre linear."""
    R = _slerp(Ta[:3, :3], Tb[:3, :3], a)
    ca, cb = -Ta[:3, :3].T @ Ta[:3, 3], -Tb[:3, :3].T @ Tb[:3, 3]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ ((1 - a) * ca + a * cb)
    return T


def complete_poses(world_to_camera: list, registered_after: set[str] | list[str], names: list[str]
                   ) -> tuple[list[np.ndarray | None], list[str | None]]:
    """(a pose for every frame, its source): "sfm" (the mapper's), "registered" (in
    `registered_after`), "interpolated" (between the nearest real poses in time); None and
    None only when no frame has a real pose."""
    after = set(registered_after)
    real = [t for t, T in enumerate(world_to_camera) if T is not None]
    poses: list[np.ndarray | None] = []
    sources: list[str | None] = []
    for t, T in enumerate(world_to_camera):
        if T is not None:
            poses.append(np.asarray(T, np.float64))
            sources.append("registered" if names[t] in after else "sfm")
            continue
        if not real:
            poses.append(None)
            sources.append(None)
            continue
        k = int(np.searchsorted(real, t))
        if k == 0 or k == len(real):
            near = real[0] if k == 0 else real[-1]
            poses.append(np.asarray(world_to_camera[near], np.float64).copy())
        else:
            a, b = real[k - 1], real[k]
            poses.append(interpolate_pose(np.asarray(world_to_camera[a], np.float64),
                                          np.asarray(world_to_camera[b], np.float64), (t - a) / (b - a)))
        sources.append("interpolated")
    return poses, sources
