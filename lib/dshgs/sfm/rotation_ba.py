"""Rotation-only bundle adjustment: a camera that turns in place, refined over all its pairs.

    ba = refine_rotations(inliers, K, rotations, refine_focal=True)
    ba.rotations     world_to_camera [3,3] per frame (None where the input had none)
    ba.K             the intrinsics (focal refined when asked)
    ba.stats         residuals before and after, iterations, what was refined

Why: chain_rotations places each frame from its predecessors, so a pan's error grows with
its length (DAVIS blackswan: 05's pose refinement had to turn the end frames by 0.6 deg),
and a focal length that is off shows up as a rotation error that grows with the pan angle,
which no per-camera correction downstream can undo. Here every rotation and the focal length
are fitted together to the homography inliers of every linked pair, the ray-space cost of
panorama stitching (Brown & Lowe 2007) with pixel residuals: each match carried from one
frame into the other by K R_j R_i^T K^-1 and back (the symmetric transfer error). Huber-
robust at the homography threshold; the first placed frame is the gauge (held fixed).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .degenerate import nearest_rotation

MAX_MATCHES_PER_PAIR = 120   # a seeded subsample per pair: enough to fix 3 dof, bounded cost
MAX_MATCHES = 200_000        # in all: a long pan (600 frames x 10 pairs) takes fewer per pair
MIN_PAIR_MATCHES = 12


@dataclass
class RotationBA:
    rotations: list[np.ndarray | None]
    K: np.ndarray
    stats: dict = field(default_factory=dict)


def rodrigues(w: np.ndarray) -> np.ndarray:
    """exp of so(3) for rotation vectors [N,3] -> [N,3,3] (float64; exact near 0)."""
    w = np.asarray(w, np.float64).reshape(-1, 3)
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-8
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(th) / safe)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(th)) / safe ** 2)
    x, y, z = w[:, 0], w[:, 1], w[:, 2]
    zero = np.zeros_like(x)
    W = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1),
                  np.stack([-y, x, zero], -1)], 1)
    return np.eye(3)[None] + a[:, None, None] * W + b[:, None, None] * (W @ W)


def _skew(v: np.ndarray) -> np.ndarray:
    """[v]x for v [N,3] -> [N,3,3]."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1), np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], 1)


def transfer(a: np.ndarray, Ri: np.ndarray, Rj: np.ndarray, f: float, cx: float, cy: float,
             jacobian: bool = False):
    """Pixels a [N,2] of frame i carried to frame j by K R_j R_i^T K^-1 (Ri, Rj [N,3,3]
    world_to_camera). Returns x [N,2]; with jacobian, (x, d x / d delta_i, d x / d delta_j
    [N,2,3] for R <- exp(delta) R, d x / d log f [N,2])."""
    u = np.c_[(a[:, 0] - cx) / f, (a[:, 1] - cy) / f, np.ones(len(a))]
    M = Rj @ np.transpose(Ri, (0, 2, 1))
    q = np.einsum("nij,nj->ni", M, u)
    x = np.c_[f * q[:, 0] / q[:, 2] + cx, f * q[:, 1] / q[:, 2] + cy]
    if not jacobian:
        return x
    z = q[:, 2]
    P = np.zeros((len(a), 2, 3))                     # d x / d q
    P[:, 0, 0] = P[:, 1, 1] = f / z
    P[:, 0, 2] = -f * q[:, 0] / z ** 2
    P[:, 1, 2] = -f * q[:, 1] / z ** 2
    J_i = P @ M @ _skew(u)                           # q' = M (u + [u]x delta_i)
    J_j = -P @ _skew(q)                              # q' = q - [q]x delta_j
    du = np.c_[-(a[:, 0] - cx) / f, -(a[:, 1] - cy) / f, np.zeros(len(a))]   # f du/df
    J_f = f * np.c_[q[:, 0] / z, q[:, 1] / z] + np.einsum("nij,nj->ni", P, np.einsum("nij,nj->ni", M, du))
    return x, J_i, J_j, J_f


def _huber(n: np.ndarray, c: float) -> float:
    return float(np.sum(np.where(n <= c, 0.5 * n ** 2, c * (n - 0.5 * c))))


def refine_rotations(inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], K: np.ndarray,
                     rotations: list[np.ndarray | None], refine_focal: bool, loss_px: float = 1.5,
                     max_per_pair: int = MAX_MATCHES_PER_PAIR, seed: int = 0,
                     max_iterations: int = 50) -> RotationBA:
    """inliers: (i, j) -> (x_i [m,2], x_j [m,2]) pixel matches that the pair's homography
    explains; K: [3,3] (square pixels, principal point kept); rotations: the initial
    world_to_camera rotations (chain_rotations), None for unplaced frames (left out).

    Levenberg-Marquardt on the symmetric transfer error (pixel residuals; a ray-space cost
    favours a shorter focal length, whose wider rays shrink the errors at the image edges:
    0.3 % short on an exact pan with 0.3 px noise), Huber weights at loss_px (IRLS),
    rotations updated on SO(3). Returns the refined rotations and K; the input where there
    is too little to refine or the fit is no better."""
    from scipy.sparse import csr_matrix

    placed = [i for i, R in enumerate(rotations) if R is not None]
    K = np.asarray(K, np.float64).copy()
    f0, cx, cy = 0.5 * (K[0, 0] + K[1, 1]), K[0, 2], K[1, 2]
    rng = np.random.default_rng(seed)
    max_per_pair = max(MIN_PAIR_MATCHES, min(max_per_pair, MAX_MATCHES // max(len(inliers), 1)))
    pi, pj, xa, xb = [], [], [], []
    for (i, j), (x1, x2) in sorted(inliers.items()):
        if rotations[i] is None or rotations[j] is None or len(x1) < MIN_PAIR_MATCHES:
            continue
        take = np.sort(rng.choice(len(x1), max_per_pair, replace=False)) if len(x1) > max_per_pair else slice(None)
        xa.append(np.asarray(x1, np.float64)[take])
        xb.append(np.asarray(x2, np.float64)[take])
        pi.append(np.full(len(xa[-1]), i))
        pj.append(np.full(len(xb[-1]), j))
    if len(placed) < 2 or not xa:
        return RotationBA(list(rotations), K, {"refined": False, "why": "fewer than two linked frames"})
    # both directions: (source pixel, target pixel, source frame, target frame)
    src, dst = np.concatenate(xa + xb), np.concatenate(xb + xa)
    fs, ft = np.concatenate(pi + pj), np.concatenate(pj + pi)
    ref = placed[0]                                   # the gauge
    upd = np.array([i for i in placed if i != ref], int)
    col = np.full(len(rotations), -1)
    col[upd] = 3 * np.arange(len(upd))
    n_par = 3 * len(upd) + (1 if refine_focal else 0)
    m = len(src)
    rows2 = np.arange(2 * m).reshape(m, 2)

    def residual(R, f):
        return transfer(src, R[fs], R[ft], f, cx, cy) - dst

    R = np.stack([r if r is not None else np.eye(3) for r in rotations]).astype(np.float64)
    f = f0
    r0 = np.linalg.norm(residual(R, f), axis=1)
    c_now, lam, it = _huber(r0, loss_px), 1e-4, 0
    for it in range(1, max_iterations + 1):
        x, J_i, J_j, J_f = transfer(src, R[fs], R[ft], f, cx, cy, jacobian=True)
        res = x - dst
        nrm = np.linalg.norm(res, axis=1)
        w = np.sqrt(np.where(nrm <= loss_px, 1.0, loss_px / np.maximum(nrm, 1e-12)))
        vals, rws, cls = [], [], []
        for frames, Jb in ((fs, J_i), (ft, J_j)):
            sel = col[frames] >= 0
            rb, cb = np.broadcast_arrays(rows2[sel][:, :, None],
                                         col[frames[sel]][:, None, None] + np.arange(3)[None, None, :])
            vals.append((Jb[sel] * w[sel, None, None]).ravel())
            rws.append(rb.ravel())
            cls.append(cb.ravel())
        if refine_focal:
            vals.append((J_f * w[:, None]).ravel())
            rws.append(rows2.ravel())
            cls.append(np.full(2 * m, n_par - 1))
        J = csr_matrix((np.concatenate(vals), (np.concatenate(rws), np.concatenate(cls))), shape=(2 * m, n_par))
        A = (J.T @ J).toarray()
        g = J.T @ (res * w[:, None]).ravel()
        accepted = converged = False
        for _ in range(12):
            try:
                step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
            except np.linalg.LinAlgError:  # singular even damped: damp more
                lam *= 10
                continue
            R_new = R.copy()
            R_new[upd] = rodrigues(step[: 3 * len(upd)].reshape(-1, 3)) @ R[upd]
            f_new = f * float(np.exp(step[-1])) if refine_focal else f
            c_new = _huber(np.linalg.norm(residual(R_new, f_new), axis=1), loss_px)
            if c_new < c_now:
                converged = c_now - c_new < 1e-9 * c_now
                R, f, c_now, lam, accepted = R_new, f_new, c_new, max(lam / 10, 1e-12), True
                break
            lam *= 10
        if not accepted or converged:
            break
    r1 = np.linalg.norm(residual(R, f), axis=1)
    stats = {"refined": True, "frames": len(placed), "pairs": len(xa), "matches": m // 2,
             "focal_refined": bool(refine_focal), "focal_before": round(float(f0), 3), "focal_after": round(float(f), 3),
             "median_px_before": round(float(np.median(r0)), 4), "median_px_after": round(float(np.median(r1)), 4),
             "p90_px_before": round(float(np.quantile(r0, 0.9)), 4), "p90_px_after": round(float(np.quantile(r1, 0.9)), 4),
             "iterations": it}
    if not np.isfinite(r1).all() or np.median(r1) > np.median(r0) or not (0.25 * f0 < f < 4.0 * f0):
        return RotationBA(list(rotations), K, {**stats, "refined": False, "why": "no better than the chain"})
    K[0, 0] = K[1, 1] = f
    return RotationBA([None if rotations[i] is None else nearest_rotation(R[i]) for i in range(len(rotations))], K, stats)
