"""Multi-view triangulation of many tracks at once, in float64: DLT, then Gauss-Newton on the
reprojection error.

    fit = triangulate(rays, valid, world_to_camera, focal_px)
    fit.residual_px [N,L]   reprojection error of each observation (pixels, NaN if absent)
    fit.depth [N,L]         z of the point in each camera (negative: behind it)
    fit.angle [N]           angle between the first and last viewing rays (radians)

`rays` are normalised image coordinates (x/z, y/z of the camera ray: pixels undistorted by
the camera model), so the residual is exact for any camera model up to the focal scaling.
With `info` [N,L,2,2] (aperture.py: each observation's structure tensor, normalised to
trace 2) the fit and the residual are weighted: sum r^T W r. A match on a
straight edge or a stripe is only measured across it (it may slide along, the aperture
problem), so only that component is evidence; at a corner W = I and nothing changes.
A track whose views share one camera centre (stage 04's rotation and fixed modes) has no
depth: it is fitted as a direction (a point at infinity, depth inf), and its residual is
how far its observations stray from one fixed ray, the multi-view test of a turning camera.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TrackFit:
    """X [N,3] world points (inf where the DLT put it at infinity); residual_px, depth [N,L]
    (NaN where absent); rms_px [N] over the track's observations; angle [N] radians;
    at_infinity [N] bool."""

    X: np.ndarray
    residual_px: np.ndarray
    depth: np.ndarray
    rms_px: np.ndarray
    angle: np.ndarray
    at_infinity: np.ndarray


def triangulate(rays: np.ndarray, valid: np.ndarray, R: np.ndarray, t: np.ndarray,
                focal_px: float, iterations: int = 5, info: np.ndarray | None = None) -> TrackFit:
    """rays [N,L,2] normalised coordinates; valid [N,L] bool; R [N,L,3,3], t [N,L,3] the
    world_to_camera of each observation's frame; focal_px converts normalised residuals to
    pixels; info [N,L,2,2] optional per-observation weights (None: identity). Every track
    needs >= 2 valid observations."""
    rays = np.where(valid[..., None], rays, 0.0).astype(np.float64)
    P = np.concatenate([R, t[..., None]], axis=-1)  # [N,L,3,4]
    # DLT: u p3 - p1 = 0, v p3 - p2 = 0 per observation, rows normalised for conditioning
    A = np.concatenate([rays[..., 0:1] * P[..., 2, :] - P[..., 0, :],
                        rays[..., 1:2] * P[..., 2, :] - P[..., 1, :]], axis=1)  # [N,2L,4]
    v2 = np.concatenate([valid, valid], axis=1)
    norm = np.linalg.norm(A, axis=-1, keepdims=True)
    A = np.where(v2[..., None], A / np.maximum(norm, 1e-12), 0.0)
    _, _, Vh = np.linalg.svd(A)
    Xh = Vh[:, -1, :]  # [N,4]
    # cameras that share one centre (a camera that only turns, or does not move): every
    # point on a viewing ray fits, the centre itself too (an exact null vector of A), so
    # the track is its direction alone, a point at infinity
    shared = _shared_centre(R, t, valid)
    if shared.any():
        Xh[shared] = _direction_fit(rays[shared], valid[shared], R[shared],
                                    None if info is None else info[shared])
    scale = np.linalg.norm(Xh[:, :3], axis=1)
    at_inf = shared | (np.abs(Xh[:, 3]) < 1e-9 * np.maximum(scale, 1e-300))
    X = np.where(at_inf[:, None], np.inf, Xh[:, :3] / np.where(at_inf, 1.0, Xh[:, 3])[:, None])
    fin = ~at_inf
    for _ in range(iterations if fin.any() else 0):
        X[fin] = _gauss_newton_step(X[fin], rays[fin], valid[fin], R[fin], t[fin],
                                    None if info is None else info[fin])
    # residuals: finite points in Euclidean form, points at infinity by their direction
    Xc = np.where(fin[:, None, None], np.einsum("nlij,nj->nli", R, np.where(fin[:, None], X, 0.0))
                  + t, np.einsum("nlij,nj->nli", R, Xh[:, :3]))
    z = Xc[..., 2]
    proj = Xc[..., :2] / np.where(np.abs(z) < 1e-300, 1e-300, z)[..., None]
    d = proj - rays
    if info is None:
        res = np.linalg.norm(d, axis=-1) * float(focal_px)
    else:
        res = np.sqrt(np.maximum(np.einsum("nla,nlab,nlb->nl", d, info, d), 0.0)) * float(focal_px)
    res = np.where(valid, res, np.nan)
    depth = np.where(valid & fin[:, None], z, np.where(valid, np.inf, np.nan))
    n = valid.sum(1)
    rms = np.sqrt(np.nansum(res ** 2, axis=1) / np.maximum(n, 1))
    return TrackFit(X, res, depth, rms, _ray_angle(rays, valid, R), at_inf)


def _shared_centre(R: np.ndarray, t: np.ndarray, valid: np.ndarray, rel: float = 1e-9) -> np.ndarray:
    """[N] bool: every valid view of the track has the same camera centre (to `rel` of the
    centres' own scale, at least 1)."""
    C = -np.einsum("nlji,nlj->nli", R, t)
    first = np.argmax(valid, axis=1)
    d = np.linalg.norm(C - C[np.arange(len(C)), first][:, None], axis=-1)
    d = np.where(valid, d, 0.0)
    size = np.maximum(np.linalg.norm(np.where(valid[..., None], C, 0.0), axis=-1).max(1), 1.0)
    return d.max(1) <= rel * size


def _direction_fit(rays: np.ndarray, valid: np.ndarray, R: np.ndarray,
                   info: np.ndarray | None = None) -> np.ndarray:
    """[N,4] homogeneous points at infinity (d, 0), d the world direction whose image best
    fits the rays of views sharing a centre: the DLT rows of R alone (the centre drops
    out, R (c + s d) + t = s R d), then Gauss-Newton on the reprojection error; d is turned
    to face the cameras."""
    A = np.concatenate([rays[..., 0:1] * R[..., 2, :] - R[..., 0, :],
                        rays[..., 1:2] * R[..., 2, :] - R[..., 1, :]], axis=1)  # [N,2L,3]
    v2 = np.concatenate([valid, valid], axis=1)
    A = np.where(v2[..., None], A / np.maximum(np.linalg.norm(A, axis=-1, keepdims=True), 1e-12), 0.0)
    d = np.linalg.svd(A)[2][:, -1, :]
    z = np.einsum("nlj,nj->nl", R[..., 2, :], d)
    d *= np.where(np.nansum(np.where(valid, z, 0.0), axis=1) < 0, -1.0, 1.0)[:, None]
    # the same reprojection error as a finite point, with the centre at the origin: a point
    # far along d stands in for the direction (its distance is irrelevant to the fit)
    zero = np.zeros(R.shape[:2] + (3,))
    for _ in range(5):
        d = _gauss_newton_step(d, rays, valid, R, zero, info)
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    return np.concatenate([d, np.zeros((len(d), 1))], axis=1)


def _gauss_newton_step(X, rays, valid, R, t, info=None):
    """One damped Gauss-Newton step of sum r^T W r, r = proj(R X + t) - ray, over the valid
    views (W = info, or the identity)."""
    Xc = np.einsum("nlij,nj->nli", R, X) + t
    z = Xc[..., 2]
    zs = np.where(np.abs(z) < 1e-12, 1e-12, z)
    proj = Xc[..., :2] / zs[..., None]
    r = np.where(valid[..., None], proj - rays, 0.0)  # [N,L,2]
    # d proj / d Xc = [[1/z, 0, -x/z^2], [0, 1/z, -y/z^2]]
    dP = np.zeros(Xc.shape[:2] + (2, 3))
    dP[..., 0, 0] = 1 / zs
    dP[..., 1, 1] = 1 / zs
    dP[..., 0, 2] = -Xc[..., 0] / zs ** 2
    dP[..., 1, 2] = -Xc[..., 1] / zs ** 2
    J = np.einsum("nlab,nlbc->nlac", dP, R) * valid[..., None, None]
    if info is None:
        JtJ = np.einsum("nlai,nlaj->nij", J, J)
        Jtr = np.einsum("nlai,nla->ni", J, r)
    else:
        WJ = np.einsum("nlab,nlbj->nlaj", info, J)
        JtJ = np.einsum("nlai,nlaj->nij", J, WJ)
        Jtr = np.einsum("nlai,nla->ni", WJ, r)
    damp = 1e-9 * np.trace(JtJ, axis1=1, axis2=2)[:, None, None] * np.eye(3)
    try:
        dx = np.linalg.solve(JtJ + damp, -Jtr[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return X
    new = X + dx
    ok = np.isfinite(new).all(1)
    return np.where(ok[:, None], new, X)


def _ray_angle(rays, valid, R) -> np.ndarray:
    """Angle between the world directions of each track's first and last valid rays."""
    N, L = valid.shape
    first = np.argmax(valid, axis=1)
    last = L - 1 - np.argmax(valid[:, ::-1], axis=1)
    idx = np.arange(N)

    def world_ray(k):
        d = np.concatenate([rays[idx, k], np.ones((N, 1))], axis=1)
        return np.einsum("nji,nj->ni", R[idx, k], d)  # R^T d

    a, b = world_ray(first), world_ray(last)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ni,ni->n", a, b))
