"""Camera paths for novel views, in the scene's normalised frame (world_to_camera [4,4],
OpenCV axes: x right, y down, z forward).

    input   the input cameras, one per frame (an unregistered frame: the nearest registered)
    interp  a smooth path through the registered cameras in order: centres interpolated
            linearly, rotations by slerp, `n` poses evenly spread along the sequence
    spiral  around the mean input camera (NeRF's render_path_spiral): the centre moves on
            an ellipse in the camera's image plane (radius: the spread of the input
            centres, at least 5 % of the focus distance) with a depth wobble, always
            looking at the focus point
    orbit   a full circle around the focus point, at the mean camera's distance from it,
            in the plane orthogonal to the mean "up" of the input cameras, starting at the
            mean camera

The focus point is on the mean camera's optical axis at the median depth of the static
Gaussians in front of it.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import DshgsError

PATHS = ("input", "orbit", "spiral", "interp")


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """world_to_camera [4,4] of a camera at `center` looking at `target`; `up` is the world
    direction that should point up in the image (-y in OpenCV axes)."""
    z = target - center
    z = z / max(np.linalg.norm(z), 1e-12)
    x = np.cross(-up, z)  # OpenCV axes are right-handed: x = y cross z, with y = -up (image down)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ center
    return T


def _quat(R: np.ndarray) -> np.ndarray:
    """wxyz of a rotation matrix (float64)."""
    from ..gaussians4d.demote import rotmat_to_quat

    return rotmat_to_quat(torch.from_numpy(R[None]).double())[0].numpy()


def _rotmat(q: np.ndarray) -> np.ndarray:
    from ..raster.projection import quat_to_rotmat

    return quat_to_rotmat(torch.from_numpy(q[None]).double())[0].numpy()


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    th = math.acos(d)
    return (math.sin((1 - u) * th) * q0 + math.sin(u * th) * q1) / math.sin(th)


def _centers_rotations(viewmats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = viewmats[:, :3, :3]
    return -np.einsum("nji,nj->ni", R, viewmats[:, :3, 3]), R


def focus_point(viewmats: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(mean centre [3], focus point [3], focus distance) of registered cameras [C,4,4]
    and static points [M,3] (normalised frame)."""
    C, R = _centers_rotations(viewmats)
    mean_c = C.mean(0)
    fwd = R[:, 2].mean(0)
    fwd = fwd / max(np.linalg.norm(fwd), 1e-12)
    depth = (points - mean_c) @ fwd
    front = depth[depth > 1e-3]
    dist = float(np.median(front)) if len(front) else 1.0
    return mean_c, mean_c + dist * fwd, dist


def camera_path(kind: str, viewmats: np.ndarray, registered: np.ndarray, points: np.ndarray,
                n: int) -> np.ndarray:
    """[n,4,4] world_to_camera of path `kind` (see the module docstring); `input` ignores n
    and returns one pose per frame."""
    if kind not in PATHS:
        raise DshgsError(f"--path {kind!r}: use one of {', '.join(PATHS)}")
    viewmats = np.asarray(viewmats, np.float64)
    if kind == "input":
        return viewmats
    reg = viewmats[np.asarray(registered, bool)]
    if len(reg) == 0:
        raise DshgsError("no registered camera to build a path from; re-run 04_sfm")
    C, R = _centers_rotations(reg)
    up = -R[:, 1].mean(0)
    up = up / max(np.linalg.norm(up), 1e-12)
    if kind == "interp":
        u = np.linspace(0, len(reg) - 1, n)
        out = []
        for x in u:
            i = min(int(x), len(reg) - 2) if len(reg) > 1 else 0
            f = x - i if len(reg) > 1 else 0.0
            j = min(i + 1, len(reg) - 1)
            q = slerp(_quat(R[i]), _quat(R[j]), f)
            c = (1 - f) * C[i] + f * C[j]
            T = np.eye(4)
            T[:3, :3] = _rotmat(q)
            T[:3, 3] = -T[:3, :3] @ c
            out.append(T)
        return np.stack(out)
    mean_c, focus, dist = focus_point(reg, points)
    if kind == "orbit":
        v = mean_c - focus
        v_par = v - np.dot(v, up) * up
        radius = max(np.linalg.norm(v_par), 1e-6)
        e1 = v_par / radius
        e2 = np.cross(up, e1)
        height = np.dot(v, up) * up
        return np.stack([look_at(focus + height + radius * (math.cos(a) * e1 + math.sin(a) * e2), focus, up)
                         for a in np.linspace(0, 2 * math.pi, n, endpoint=False)])
    # spiral: in the mean camera's own axes
    Rm = _rotmat(_quat(R[len(R) // 2]))
    spread = np.percentile(np.abs((C - mean_c) @ Rm.T), 90, axis=0) if len(C) > 1 else np.zeros(3)
    rad = np.maximum(spread, 0.05 * dist)
    out = []
    for a in np.linspace(0, 2 * math.pi, n, endpoint=False):
        offset = np.array([math.cos(a) * rad[0], -math.sin(a) * rad[1], -math.sin(0.5 * a) * rad[2]])
        out.append(look_at(mean_c + Rm.T @ offset, focus, up))
    return np.stack(out)
