"""One object's tracks as a rigid body: structure from motion in the object's own frame.

    fit = object_poses(xy, frame, K, threshold_px=2.0)
    fit.poses {frame: object_to_camera [4,4]}, fit.points [N,3] (NaN: not triangulated)

If the object is rigid, every observation of it is a fixed point X of its frame seen
through one SE(3) per frame, x = K (R_f X + t_f), whatever the camera and the object do:
the object's motion and the camera's compose into that one transform. So the object's
tracks alone are an SfM problem with the object as the scene: two frames give an
essential matrix and a first triangulation, PnP adds the other frames, new tracks are
triangulated as frames join, and a bundle adjustment (Huber, in pixels) polishes all.
The object frame is the first reference camera's, at an arbitrary scale (two views fix
the translation up to scale; rigidity.py fixes it against the ground). Nothing here
decides whether the object is rigid: a deforming one gets a fit too, and its residual
(rigidity.py) says it does not hold.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

MIN_SHARED = 12      # tracks two frames must share to start, or a frame needs for PnP
MIN_ANGLE_DEG = 1.0  # median triangulation angle of the starting pair (below: no depth)
# The residuals that judge a fit come from tracks this long: a 2-view track has one degree
# of freedom left for any motion, so short tracks dilute a deformation into the noise
# (synth rigidbox blob: median 0.09 px over all tracks, a deformation of several px).
MIN_JUDGED_LENGTH = 4


@dataclass
class ObjectFit:
    poses: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> object_to_camera [4,4]
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [N,3], NaN: none
    residuals_px: np.ndarray = field(default_factory=lambda: np.zeros(0))  # every observation, after BA
    reference: tuple[int, int] | None = None
    # The BA's robust cost over all its observations (2 x least_squares' cost: the sum of
    # squared residuals, Huber beyond threshold_px), their count and the free parameters:
    # what an information criterion compares against another model of the same tracks.
    cost_px2: float = float("nan")
    n_obs: int = 0
    n_params: int = 0
    # every start's bundle-adjusted fit, this one included: a stricter model (planar_motion.py)
    # re-ranks them, as a depth-reversed start may fit six dof best and a planar motion worst
    starts: list = field(default_factory=list, repr=False)

    @property
    def ok(self) -> bool:
        return len(self.poses) >= 2


def _project(X: np.ndarray, T: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = X @ T[:3, :3].T + T[:3, 3]
    z = c[:, 2]
    uv = c[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[:, None] * [K[0, 0], K[1, 1]] + K[:2, 2]
    return uv, z


def reprojection_residuals(xy: np.ndarray, frame: np.ndarray, world_to_camera: np.ndarray,
                           K: np.ndarray) -> np.ndarray:
    """Residuals [M] px of every observation of tracks triangulated (DLT) under known
    cameras world_to_camera [F,4,4]: the same statistic as an object fit's `residuals_px`,
    for static tracks (the matcher's noise on this clip)."""
    out = []
    for n in range(len(xy)):
        v = frame[n] >= 0
        if v.sum() < MIN_JUDGED_LENGTH:
            continue
        obs = [(world_to_camera[f], x) for f, x in zip(frame[n][v], xy[n][v])]
        X = _triangulate(obs, K)
        if not np.all(np.isfinite(X)):
            continue
        out += [float(np.linalg.norm(_project(X[None], T, K)[0][0] - x)) for T, x in obs]
    return np.asarray(out)


def _triangulate(obs: list[tuple[np.ndarray, np.ndarray]], K: np.ndarray) -> np.ndarray:
    """DLT over any number of (object_to_camera [4,4], xy [2]) views -> X [3]."""
    rows = []
    for T, x in obs:
        P = K @ T[:3]
        rows += [x[0] * P[2] - P[0], x[1] * P[2] - P[1]]
    X = np.linalg.svd(np.asarray(rows))[2][-1]
    return X[:3] / X[3] if abs(X[3]) > 1e-12 else np.full(3, np.nan)


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(t).reshape(3)
    return T


def _starts(by_frame, K, threshold_px, n_starts):
    """Up to n_starts starting pairs, the most essential-matrix inliers first, among frame
    pairs whose shared tracks triangulate at a median angle of MIN_ANGLE_DEG or more. Why
    several: a small object seen across a small angle is nearly affine, where a structure and
    its depth reversal fit two views alike, and a start in the reversed one stays there
    (synth rigidbox cart, 800 tracks: the best pair's start ended 88 deg off after 19
    frames); the caller keeps the start whose bundle adjustment fits best."""
    frames = sorted(by_frame)
    cands = []
    for a in frames:
        for b in frames:
            if b <= a:
                continue
            shared = np.intersect1d(by_frame[a][0], by_frame[b][0])
            if len(shared) < MIN_SHARED:
                continue
            xa = by_frame[a][1][np.searchsorted(by_frame[a][0], shared)]
            xb = by_frame[b][1][np.searchsorted(by_frame[b][0], shared)]
            E, m = cv2.findEssentialMat(xa, xb, K, cv2.RANSAC, 0.999, threshold_px)
            if E is None or E.shape != (3, 3):
                continue
            n, R, t, m2 = cv2.recoverPose(E, xa, xb, K, mask=m.copy())
            inl = m2.ravel() > 0
            if n < MIN_SHARED:
                continue
            # angle between the two viewing rays of each inlier, in camera a's frame
            cb = -R.T @ t.ravel()  # camera b's centre in a's frame
            X = cv2.triangulatePoints(K @ np.eye(3, 4), K @ np.hstack([R, t]), xa[inl].T, xb[inl].T)
            X = (X[:3] / X[3]).T
            u, v = X, X - cb
            cos = np.einsum("ij,ij->i", u, v) / np.maximum(np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1), 1e-12)
            ang = float(np.degrees(np.median(np.arccos(np.clip(cos, -1, 1)))))
            if ang < MIN_ANGLE_DEG:
                continue
            cands.append((n, ang, a, b, R, t.ravel(), shared[inl], X))
    return sorted(cands, key=lambda c: -c[0])[:n_starts]


def object_poses(xy: np.ndarray, frame: np.ndarray, K: np.ndarray, threshold_px: float = 2.0,
                 ba_iterations: int = 50, n_starts: int = 3) -> ObjectFit:
    """Poses of one object's tracks. xy [N,L,2] pixels (NaN after a track ends), frame [N,L]
    (-1 after the end), K [3,3]. Returns an ObjectFit (no poses when no pair qualifies)."""
    K = np.asarray(K, np.float64)
    N = len(xy)
    by_frame = observations(xy, frame)
    best = ObjectFit(points=np.full((N, 3), np.nan))
    done = []
    for start in _starts(by_frame, K, threshold_px, n_starts):
        fit = _grow(start, by_frame, K, threshold_px, N)
        if fit.ok:
            _bundle_adjust(fit, by_frame, K, threshold_px, ba_iterations)
        if fit.ok and len(fit.residuals_px):
            done.append(fit)
            if not best.ok or _better(fit, best):
                best = fit
    best.starts = done
    return best


def observations(xy: np.ndarray, frame: np.ndarray) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{frame: (track ids [n] ascending, xy [n,2] float64)}, one observation per track and frame."""
    by_frame: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    tr, col = np.nonzero(frame >= 0)
    for f in np.unique(frame[tr, col]):
        sel = frame[tr, col] == f
        order = np.argsort(tr[sel], kind="stable")
        t_ids, xs = tr[sel][order], xy[tr[sel], col[sel]][order]
        t_ids, first = np.unique(t_ids, return_index=True)
        by_frame[int(f)] = (t_ids, xs[first].astype(np.float64))
    return by_frame


def _better(a: ObjectFit, b: ObjectFit) -> bool:
    """More posed frames, then the smaller median residual."""
    return (len(a.poses), -np.median(a.residuals_px)) > (len(b.poses), -np.median(b.residuals_px))


def _grow(start, by_frame, K, threshold_px, N) -> ObjectFit:
    """From a starting pair: PnP for the frame seeing the most points, triangulate, repeat."""
    _, _, a, b, R, t, shared, X = start
    fit = ObjectFit(points=np.full((N, 3), np.nan))
    fit.reference = (a, b)
    fit.poses = {a: np.eye(4), b: _pose(R, t)}
    fit.points[shared] = X
    pending = [f for f in sorted(by_frame) if f not in fit.poses]
    while pending:
        counts = [(int(np.isfinite(fit.points[by_frame[f][0], 0]).sum()), f) for f in pending]
        n, f = max(counts)
        if n < MIN_SHARED:
            break
        pending.remove(f)
        ids, xs = by_frame[f]
        has = np.isfinite(fit.points[ids, 0])
        ok, rvec, tvec, inl = cv2.solvePnPRansac(fit.points[ids[has]], xs[has], K, None,
                                                 reprojectionError=threshold_px, iterationsCount=200,
                                                 flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < MIN_SHARED:
            continue
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(fit.points[ids[has]][inl], xs[has][inl], K, None, rvec, tvec)
        fit.poses[f] = _pose(cv2.Rodrigues(rvec)[0], tvec)
        _triangulate_new(fit, by_frame, K, threshold_px)
    _triangulate_new(fit, by_frame, K, threshold_px)
    return fit


def _triangulate_new(fit: ObjectFit, by_frame, K, threshold_px) -> None:
    """Tracks seen in two or more posed frames and not yet triangulated: DLT, kept when in
    front of every camera and within threshold_px everywhere."""
    views: dict[int, list] = {}
    for f, T in fit.poses.items():
        ids, xs = by_frame[f]
        for t, x in zip(ids[~np.isfinite(fit.points[ids, 0])], xs[~np.isfinite(fit.points[ids, 0])]):
            views.setdefault(int(t), []).append((T, x))
    for t, obs in views.items():
        if len(obs) < 2:
            continue
        X = _triangulate(obs, K)
        if not np.all(np.isfinite(X)):
            continue
        err = [np.linalg.norm(_project(X[None], T, K)[0][0] - x) for T, x in obs]
        zs = [(_project(X[None], T, K)[1][0]) for T, _ in obs]
        if max(err) <= threshold_px and min(zs) > 0:
            fit.points[t] = X


def _bundle_adjust(fit: ObjectFit, by_frame, K, threshold_px, iterations) -> None:
    """Poses (all but the first reference frame, which fixes the gauge) and points, Huber
    loss at threshold_px; sets fit.residuals_px (the observations of triangulated tracks seen
    MIN_JUDGED_LENGTH times or more)."""
    frames = sorted(fit.poses)
    fixed = fit.reference[0]
    free = [f for f in frames if f != fixed]
    pts = np.flatnonzero(np.isfinite(fit.points[:, 0]))
    pidx = {int(p): k for k, p in enumerate(pts)}
    obs_f, obs_p, obs_x = [], [], []
    for f in frames:
        ids, xs = by_frame[f]
        for t, x in zip(ids, xs):
            if int(t) in pidx:
                obs_f.append(f)
                obs_p.append(pidx[int(t)])
                obs_x.append(x)
    if not obs_x:
        return
    obs_f, obs_p, obs_x = np.asarray(obs_f), np.asarray(obs_p), np.asarray(obs_x)
    long_obs = np.bincount(obs_p, minlength=len(pts))[obs_p] >= MIN_JUDGED_LENGTH
    fslot = {f: k for k, f in enumerate(free)}
    x0 = [np.concatenate([cv2.Rodrigues(fit.poses[f][:3, :3])[0].ravel(), fit.poses[f][:3, 3]]) for f in free]
    x0 = np.concatenate([np.concatenate(x0) if x0 else np.zeros(0), fit.points[pts].ravel()])
    nf = 6 * len(free)

    def unpack(x):
        T = {fixed: fit.poses[fixed]}
        for f, k in fslot.items():
            T[f] = _pose(cv2.Rodrigues(x[6 * k:6 * k + 3])[0], x[6 * k + 3:6 * k + 6])
        return T, x[nf:].reshape(-1, 3)

    def residual(x):
        T, P = unpack(x)
        out = np.empty((len(obs_x), 2))
        for f in frames:
            s = obs_f == f
            out[s] = _project(P[obs_p[s]], T[f], K)[0] - obs_x[s]
        return out.ravel()

    A = lil_matrix((2 * len(obs_x), len(x0)), dtype=np.int8)
    rows = np.arange(len(obs_x))
    for k in range(6):
        for r in (0, 1):
            has = np.asarray([f in fslot for f in obs_f])
            A[2 * rows[has] + r, np.asarray([6 * fslot[f] for f in obs_f[has]]) + k] = 1
    for k in range(3):
        for r in (0, 1):
            A[2 * rows + r, nf + 3 * obs_p + k] = 1
    sol = least_squares(residual, x0, jac_sparsity=A, loss="huber", f_scale=threshold_px,
                        max_nfev=iterations, x_scale="jac", method="trf")
    T, P = unpack(sol.x)
    fit.poses = T
    fit.points[pts] = P
    r = np.linalg.norm(residual(sol.x).reshape(-1, 2), axis=1)
    fit.residuals_px = r[long_obs]
    fit.cost_px2, fit.n_obs = 2.0 * float(sol.cost), len(obs_x)
    fit.n_params = len(x0) - 1  # the overall scale is a gauge of the monocular object frame
