"""Cameras and ray intersections for the synthetic scenes (numpy, float64).

Conventions (the project's): OpenCV camera axes (x right, y down, z forward),
`world_to_camera [4,4]`, K [3,3] in COLMAP's pixel convention (the centre of pixel
(x, y) is (x + 0.5, y + 0.5)). Primary ray directions are left unnormalised with a
camera-frame z of 1, so a primary ray's parameter t *is* the hit's z-depth.
"""
from __future__ import annotations

import functools

import numpy as np

# Hits closer than this (metres) are ignored: shadow rays start on a surface.
T_MIN = 1e-6


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """K [3,3] of a pinhole camera with square pixels and a centred principal point."""
    fx = width / (2.0 * np.tan(np.radians(hfov_deg) / 2.0))
    return np.array([[fx, 0.0, width / 2.0], [0.0, fx, height / 2.0], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])
            ) -> np.ndarray:
    """world_to_camera [4,4] of a camera at `eye` looking at `target`, no roll.

    `up` is the world's up direction; the camera's y axis (down) is opposite to it
    as far as the viewing direction allows.
    """
    eye = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    camera_to_world_rot = np.stack([right, down, forward], axis=1)
    w2c = np.eye(4)
    w2c[:3, :3] = camera_to_world_rot.T
    w2c[:3, 3] = -camera_to_world_rot.T @ eye
    return w2c


def yaw_pose(center: np.ndarray, yaw: float) -> np.ndarray:
    """object_to_world [4,4]: rotation by `yaw` radians about world z, then `center`."""
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    pose[:3, 3] = center
    return pose


def pixel_rays(K: np.ndarray, world_to_camera: np.ndarray, width: int, height: int,
               offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rays through sub-pixel positions of every pixel.

    offsets [S,2]: (dx, dy) inside a pixel, (0.5, 0.5) being its centre (COLMAP).
    Returns origin [3] (the camera centre, world) and directions [H*W*S, 3] (world,
    camera-frame z = 1), ordered pixel-major (row, column, sample).
    """
    d_cam = _camera_directions(tuple(np.asarray(K, float).ravel()), int(width), int(height),
                               tuple(np.asarray(offsets, float).ravel()))
    rot = world_to_camera[:3, :3]
    origin = -rot.T @ world_to_camera[:3, 3]
    # (rot.T @ d)^T for every row; einsum, not BLAS, whose threads thrash on a busy
    # machine for this tall-thin product (measured 7x slower under load)
    return origin, np.einsum("nj,jk->nk", d_cam, rot)


@functools.lru_cache(maxsize=8)
def _camera_directions(K: tuple, width: int, height: int, offsets: tuple) -> np.ndarray:
    """Camera-frame directions [H*W*S, 3] with z = 1 (cached: the same for every frame)."""
    K = np.asarray(K).reshape(3, 3)
    offsets = np.asarray(offsets).reshape(-1, 2)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    u = (xs[:, :, None] + offsets[None, None, :, 0]).reshape(-1)
    v = (ys[:, :, None] + offsets[None, None, :, 1]).reshape(-1)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], 1)
    d_cam.flags.writeable = False
    return d_cam


def intersect_plane(origins: np.ndarray, dirs: np.ndarray, point: np.ndarray,
                    normal: np.ndarray) -> np.ndarray:
    """Ray parameter t [N] of the hit with an infinite plane; inf where none (t <= T_MIN).

    origins [3] or [N,3]; dirs [N,3] or [3].
    """
    denom = dirs @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((point - origins) @ normal) / denom
    return np.where(np.isfinite(t) & (t > T_MIN), t, np.inf)


def intersect_box(origins: np.ndarray, dirs: np.ndarray, object_to_world: np.ndarray,
                  half: np.ndarray, candidates: np.ndarray | None = None) -> np.ndarray:
    """Ray parameter t [N] of the entry into an oriented box; inf where the ray misses.

    The box is |p_local| <= half [3] in the frame of object_to_world [4,4].
    origins [3] or [N,3]; dirs [N,3] or [3] (one of the two has N rows). Rays that
    start inside the box (never the case for cameras or shadow rays, which start on
    an outside surface) count as misses.

    Only the rays that may hit get the slab test (done in the box frame):
    `candidates` (int indices [M] into N, a superset of the hits, e.g. from
    camera_ray_candidates / parallel_ray_candidates), or else those that pass a
    bounding-sphere test here.
    """
    origins = np.asarray(origins, dtype=np.float64)
    dirs = np.asarray(dirs, dtype=np.float64)
    center = object_to_world[:3, 3]
    n = len(dirs) if dirs.ndim == 2 else len(origins)
    if candidates is None:
        radius2 = float(half @ half)
        w = center - origins  # [3] or [N,3]: ray origin to box centre
        if dirs.ndim == 2:  # one origin, many directions (camera rays)
            wd = dirs @ w
            ww = float(w @ w)
            dd = np.einsum("ij,ij->i", dirs, dirs)
        else:  # many origins, one direction (shadow rays)
            wd = w @ dirs
            ww = np.einsum("ij,ij->i", w, w)
            dd = float(dirs @ dirs)
        # squared distance from centre to the ray's line is ww - wd^2/dd; the sphere
        # must also not lie wholly behind the origin (wd > -r |d|)
        candidates = np.flatnonzero((ww * dd - wd * wd <= radius2 * dd)
                                    & (wd > -np.sqrt(radius2 * dd)))
    t = np.full(n, np.inf)
    idx = candidates
    if len(idx) == 0:
        return t
    o = origins[idx] if origins.ndim == 2 else origins
    d = dirs[idx] if dirs.ndim == 2 else dirs
    rot = object_to_world[:3, :3]
    o = (o - center) @ rot
    d = np.broadcast_to(d @ rot, (len(idx), 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    # 0 * inf (a ray in a slab's boundary plane, parallel to it) gives nan: such an
    # axis puts no constraint on t, like a parallel ray inside the slab
    t1 = np.nan_to_num(t1, nan=-np.inf)
    t2 = np.nan_to_num(t2, nan=np.inf)
    t_near = np.minimum(t1, t2).max(axis=-1)
    t_far = np.maximum(t1, t2).min(axis=-1)
    hit = (t_far >= t_near) & (t_near > T_MIN)
    t[idx] = np.where(hit, t_near, np.inf)
    return t


def camera_ray_candidates(origin: np.ndarray, unit_dirs: np.ndarray, center: np.ndarray,
                          radius: float) -> np.ndarray:
    """Indices of rays from one origin [3] along unit_dirs [N,3] that pass within
    `radius` of `center` [3] (and not wholly behind the origin)."""
    w = center - origin
    wd = unit_dirs @ w
    return np.flatnonzero((float(w @ w) - wd * wd <= radius * radius) & (wd > -radius))


def parallel_frame(direction: np.ndarray) -> np.ndarray:
    """[3,3] orthonormal rows (e1, e2, unit direction): coordinates for parallel rays."""
    d = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(d, e1), d])


def parallel_ray_candidates(coords: np.ndarray, frame: np.ndarray, center: np.ndarray,
                            radius: float) -> np.ndarray:
    """Indices of parallel rays that pass within `radius` of `center` [3] ahead of their
    origins. coords [3,N] = parallel_frame(direction) @ origins.T (computed once for
    all boxes): the ray lines are points in the (e1, e2) plane."""
    c = frame @ center
    near = (coords[0] - c[0]) ** 2 + (coords[1] - c[1]) ** 2 <= radius * radius
    return np.flatnonzero(near & (coords[2] < c[2] + radius))


def box_surface(points: np.ndarray, object_to_world: np.ndarray, half: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Outward normals [N,3] (world) and face uv [N,2] (metres) of points on a box surface.

    The face is the local axis where |p_local| / half is largest. uv are the other two
    local coordinates, shifted per face so that the six faces show different texture.
    """
    rot = object_to_world[:3, :3]
    local = (points - object_to_world[:3, 3]) @ rot
    axis = np.argmax(np.abs(local) / half, axis=1)
    sign = np.sign(local[np.arange(len(local)), axis])
    sign[sign == 0] = 1.0
    normal_local = np.zeros_like(local)
    normal_local[np.arange(len(local)), axis] = sign
    idx = np.arange(len(local))
    u = local[idx, (axis + 1) % 3]
    v = local[idx, (axis + 2) % 3]
    face = axis * 2 + (sign > 0)
    uv = np.stack([u + 7.0 * face, v + 3.0 * face], axis=1)
    return normal_local @ rot.T, uv


def plane_uv(points: np.ndarray, point: np.ndarray, u_axis: np.ndarray, v_axis: np.ndarray
             ) -> np.ndarray:
    """Plane coordinates uv [N,2] (metres) of points on a plane through `point`."""
    rel = points - point
    return np.stack([rel @ u_axis, rel @ v_axis], axis=1)


def project(K: np.ndarray, world_to_camera: np.ndarray, points: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [N,2] (COLMAP convention) and z-depths [N] of world points [N,3]."""
    cam = points @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
    z = cam[:, 2]
    uv = (cam[:, :2] / z[:, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return uv, z
