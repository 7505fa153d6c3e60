"""A rigid object moving on a known ground plane: one planar motion per frame (yaw about
the plane's normal and a 2D translation in it), the object's height fixed by its contact.

    pf = planar_poses(fit, by_frame, K, world_to_camera, normal, offset, scale)
    pf.object_to_world {frame: [4,4]}, pf.points [P,3] (object frame, z = height over the ground)

Why: cars, carts and sliding boxes neither roll nor pitch nor leave the ground, so three
degrees of freedom per frame describe them instead of the six of object_sfm.py. The six
leave a small object seen over a few degrees nearly affine, where noise trades rotation
against depth (synth rigidbox cart, 0.3 px jitter: a depth-reversed 6-dof fit 41 deg off);
with the cameras known and the motion in the plane, rotation and depth no longer trade.

The parametrisation: world X = o + E (Rz(theta_f) Y + (x_f, y_f, 0)), E = [e1 e2 n] the
plane's basis and o its point nearest the world origin, Y the object-frame point whose z
is its height above the ground. Gauges: the first frame's (theta, x, y) is fixed (the
points absorb a planar move of the object frame). The scale: a camera at one height over
the ground sees an object at s times the size, floating at hc (1 - s) + s h, as an equally
good planar motion, so the contact fixes it as in rigidity.py: the lowest point's height
(among tracks long enough to be judged) is held at 0. A camera that bobs makes the scale
weakly observable besides; the contact wins, it is a constraint.

Initialised from the 6-dof fit (its up direction averaged over frames, a 2D Procrustes per
frame), then a bundle adjustment (Huber, pixels) over the planar poses and the points, on
the observations the 6-dof BA used: the two costs compare like with like (rigidity.py).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from .object_sfm import MIN_JUDGED_LENGTH, ObjectFit


@dataclass
class PlanarFit:
    object_to_world: dict[int, np.ndarray] = field(default_factory=dict)
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [N,3] object frame, NaN: none
    residuals_px: np.ndarray = field(default_factory=lambda: np.zeros(0))  # long tracks' observations
    cost_px2: float = float("nan")   # as ObjectFit's
    n_obs: int = 0
    n_params: int = 0


def plane_frame(normal: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """(E [3,3] columns e1, e2, n; o [3]) of the plane n . X + offset = 0 (n made unit)."""
    n = np.asarray(normal, np.float64)
    k = np.linalg.norm(n)
    n, offset = n / k, offset / k
    a = np.eye(3)[int(np.argmin(np.abs(n)))]
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return np.column_stack([e1, np.cross(n, e1), n]), -offset * n


def _rz(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    R = np.zeros(np.shape(theta) + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def _procrustes_2d(A: np.ndarray, B: np.ndarray) -> tuple[float, np.ndarray]:
    """(theta, t [2]) minimising |Rz(theta) A + t - B| over rows of A, B [n,2]."""
    ca, cb = A.mean(0), B.mean(0)
    a, b = A - ca, B - cb
    theta = float(np.arctan2((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum(), (a * b).sum()))
    return theta, cb - _rz(theta)[:2, :2] @ ca


def planar_poses(fit: ObjectFit, by_frame: dict, K: np.ndarray, world_to_camera: np.ndarray,
                 normal: np.ndarray, offset: float, scale: float, threshold_px: float = 2.0,
                 iterations: int = 100) -> PlanarFit:
    """The planar refit of a 6-dof ObjectFit (its poses and points at `scale`, the ground
    contact's). by_frame: object_sfm.observations of the same tracks."""
    K = np.asarray(K, np.float64)
    E, o = plane_frame(normal, offset)
    frames = sorted(fit.poses)
    pts = np.flatnonzero(np.isfinite(fit.points[:, 0]))
    X = fit.points[pts] * scale
    # object -> plane coordinates per frame, from the 6-dof fit
    Q = {}
    for f in frames:
        T = fit.poses[f].copy()
        T[:3, 3] *= scale
        W = np.linalg.inv(world_to_camera[f]) @ T
        Q[f] = (E.T @ W[:3, :3], E.T @ (W[:3, 3] - o))
    up = np.mean([R[2] for R, _ in Q.values()], 0)  # the plane's normal in the object frame
    up /= np.linalg.norm(up)
    RB = plane_frame(up, 0.0)[0]  # object -> rebased object (z along the ground's normal)
    Y = X @ RB
    pose0, heights = {}, []
    for f in frames:
        R, t = Q[f]
        P = X @ R.T + t
        pose0[f] = _procrustes_2d(Y[:, :2], P[:, :2])
        heights.append(np.median(P[:, 2] - Y[:, 2]))
    Y[:, 2] += float(np.median(heights))

    obs_f, obs_p, obs_x = [], [], []
    pidx = {int(p): k for k, p in enumerate(pts)}
    for f in frames:
        for t, x in zip(*by_frame[f]):
            if int(t) in pidx:
                obs_f.append(f)
                obs_p.append(pidx[int(t)])
                obs_x.append(x)
    obs_f, obs_p, obs_x = np.asarray(obs_f), np.asarray(obs_p), np.asarray(obs_x)
    seen = np.bincount(obs_p, minlength=len(pts))
    long_pts = seen >= MIN_JUDGED_LENGTH
    # the contact: the lowest judged point sits on the ground (module docstring)
    cand = np.flatnonzero(long_pts) if long_pts.any() else np.arange(len(pts))
    contact = int(cand[np.argmin(Y[cand, 2])])
    Y[:, 2] -= Y[contact, 2]

    fixed, free = frames[0], frames[1:]
    fslot = {f: k for k, f in enumerate(free)}
    Rc = np.stack([world_to_camera[f][:3, :3] for f in frames])
    A = {f: Rc[k] @ E for k, f in enumerate(frames)}
    b = {f: Rc[k] @ o + world_to_camera[f][:3, 3] for k, f in enumerate(frames)}
    Aobs = np.stack([A[f] for f in obs_f])
    bobs = np.stack([b[f] for f in obs_f])
    slot = np.asarray([fslot.get(f, -1) for f in obs_f])
    nf = 3 * len(free)
    zmask = np.ones((len(pts), 3), bool)
    zmask[contact, 2] = False  # the contact's height is no parameter
    x0 = np.concatenate([np.asarray([[pose0[f][0], *pose0[f][1]] for f in free]).ravel(), Y[zmask]])

    def unpack(x):
        poses = np.zeros((len(free) + 1, 3))
        poses[:-1] = x[:nf].reshape(-1, 3)
        poses[-1] = [pose0[fixed][0], *pose0[fixed][1]]  # slot -1: the fixed frame
        P = np.zeros((len(pts), 3))
        P[zmask] = x[nf:]
        return poses, P

    def residual(x):
        poses, P = unpack(x)
        p = poses[slot]
        q = np.einsum("nij,nj->ni", _rz(p[:, 0]), P[obs_p])
        q[:, :2] += p[:, 1:]
        c = np.einsum("nij,nj->ni", Aobs, q) + bobs
        z = np.where(np.abs(c[:, 2]) < 1e-12, 1e-12, c[:, 2])
        uv = c[:, :2] / z[:, None] * [K[0, 0], K[1, 1]] + K[:2, 2]
        return (uv - obs_x).ravel()

    Jsp = lil_matrix((2 * len(obs_x), len(x0)), dtype=np.int8)
    rows = np.arange(len(obs_x))
    has = slot >= 0
    col_of = -np.ones((len(pts), 3), int)
    col_of[zmask] = nf + np.arange(int(zmask.sum()))
    for r in (0, 1):
        for k in range(3):
            Jsp[2 * rows[has] + r, 3 * slot[has] + k] = 1
            c = col_of[obs_p, k]
            ok = c >= 0
            Jsp[2 * rows[ok] + r, c[ok]] = 1
    sol = least_squares(residual, x0, jac_sparsity=Jsp, loss="huber", f_scale=threshold_px,
                        max_nfev=iterations, x_scale="jac", method="trf")
    poses, P = unpack(sol.x)
    out = PlanarFit(points=np.full((len(fit.points), 3), np.nan))
    out.points[pts] = P
    G = np.eye(4)
    G[:3, :3], G[:3, 3] = E, o
    for f in frames:
        th, x, y = poses[fslot.get(f, -1)]
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = _rz(th), [x, y, 0.0]
        out.object_to_world[f] = G @ M
    r = np.linalg.norm(residual(sol.x).reshape(-1, 2), axis=1)
    out.residuals_px = r[long_pts[obs_p]]
    out.cost_px2, out.n_obs, out.n_params = 2.0 * float(sol.cost), len(obs_x), len(x0)
    return out
