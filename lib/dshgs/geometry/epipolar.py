"""Two-view geometry from point matches: essential / fundamental matrices, homographies,
relative pose and the residuals that decide whether a match fits them.

Conventions (one everywhere, no conversion inside):
- Points `ptsA`, `ptsB` are [N,2] pixels in the COLMAP convention (the top-left corner of
  the image is (0, 0), so pixel (row r, col c) has its centre at (c + 0.5, r + 0.5)).
- K [3,3] is in the same convention (a centred principal point is (W/2, H/2)). Epipolar
  geometry only needs points and K to agree, so no half-pixel shift appears in here; a
  source whose K uses the pixel-index convention (OpenCV, KITTI) adds 0.5 to cx, cy at the
  edge where it is read.
- Relative pose (R, t) maps camera-A coordinates to camera-B coordinates, x_B = R x_A + t
  (OpenCV axes), i.e. world_to_camera_B = [R | t] @ world_to_camera_A; |t| = 1 because
  two views fix the translation only up to scale.
- E satisfies x_B^T K_B^-T E K_A^-1 x_A = 0 with E = [t]_x R; F = K_B^-T E K_A^-1.

Inliers are decided the same way for every robust method: a match is an inlier when its
residual under the returned model is below `threshold_px` (Sampson distance for E and F,
transfer distance |H x_A - x_B| for H), recomputed here rather than taken from the
solver's mask, so RANSAC and MAGSAC give masks with one meaning. Too few matches or a
solver that finds nothing gives (None, all-False mask): the caller decides what an
unusable pair means; nothing is guessed here.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..errors import DshgsError

METHODS = {"magsac": cv2.USAC_MAGSAC, "ransac": cv2.RANSAC, "lmeds": cv2.LMEDS}
MIN_POINTS = {"essential": 5, "fundamental": 8, "homography": 4}
REFINE_POINTS = 1500  # matches used by the least-squares polish of E


# --------------------------------------------------------------------------- helpers


def _points(pts: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(pts, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise DshgsError(f"{name} must be an [N,2] array of pixel coordinates, got shape "
                         f"{arr.shape}; pass matches as (x, y) rows")
    return arr


def _pair(ptsA: np.ndarray, ptsB: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = _points(ptsA, "ptsA"), _points(ptsB, "ptsB")
    if len(a) != len(b):
        raise DshgsError(f"ptsA has {len(a)} rows but ptsB has {len(b)}; "
                         "matches must be given as two arrays of equal length")
    return a, b


def _intrinsics(K: np.ndarray, name: str = "K") -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DshgsError(f"{name} must be a finite [3,3] intrinsic matrix with fx, fy > 0; "
                         f"got {K.tolist()}")
    return K


def _method(method: str) -> int:
    try:
        return METHODS[method]
    except KeyError:
        raise DshgsError(f"robust method {method!r} is unknown; use one of "
                         f"{sorted(METHODS)}") from None


def _homogeneous(pts: np.ndarray) -> np.ndarray:
    return np.c_[pts, np.ones(len(pts))]


def normalize_points(pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[N,2] pixels -> [N,2] normalized camera coordinates (x/z, y/z) = K^-1 [u, v, 1]."""
    pts = _points(pts, "pts")
    n = _homogeneous(pts) @ np.linalg.inv(_intrinsics(K)).T
    return n[:, :2] / n[:, 2:3]


def skew(v: np.ndarray) -> np.ndarray:
    """[3] -> [3,3] cross-product matrix: skew(v) @ w == cross(v, w)."""
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# --------------------------------------------------------------------------- models


def essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """E [3,3] = [t]_x R for x_B = R x_A + t (t is normalised to unit length)."""
    t = np.asarray(t, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(t)
    if norm == 0:
        raise DshgsError("essential_from_pose: t is zero (pure rotation has no essential "
                         "matrix); use a homography for a camera that only rotates")
    return skew(t / norm) @ np.asarray(R, dtype=np.float64)


def fundamental_from_essential(E: np.ndarray, K: np.ndarray,
                               K_b: np.ndarray | None = None) -> np.ndarray:
    """F [3,3] = K_B^-T E K_A^-1 (pixels), scaled so that |F| = 1 (Frobenius).

    K is camera A's intrinsics; K_b camera B's (defaults to K)."""
    Ka = _intrinsics(K)
    Kb = Ka if K_b is None else _intrinsics(K_b, "K_b")
    F = np.linalg.inv(Kb).T @ np.asarray(E, dtype=np.float64) @ np.linalg.inv(Ka)
    return F / np.linalg.norm(F)


def relative_motion(world_to_camera_a: np.ndarray, world_to_camera_b: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(R [3,3], t [3]) with x_B = R x_A + t, from two world_to_camera [4,4] (metric t)."""
    Ta = np.asarray(world_to_camera_a, dtype=np.float64)
    Tb = np.asarray(world_to_camera_b, dtype=np.float64)
    rel = Tb @ np.linalg.inv(Ta)
    return rel[:3, :3], rel[:3, 3]


# --------------------------------------------------------------------------- residuals


def _signed_sampson(F: np.ndarray, ha: np.ndarray, hb: np.ndarray) -> np.ndarray:
    Fa = ha @ F.T   # rows: F x_A (epipolar lines in B)
    Ftb = hb @ F    # rows: F^T x_B (epipolar lines in A)
    num = np.einsum("ij,ij->i", hb, Fa)
    den = np.sqrt(Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Ftb[:, 0] ** 2 + Ftb[:, 1] ** 2)
    return num / np.maximum(den, 1e-300)


def _inverse_2x2(M: np.ndarray) -> np.ndarray:
    """[N,2,2] inverses of symmetric positive-definite [N,2,2] matrices (closed form)."""
    a, b, c = M[:, 0, 0], M[:, 0, 1], M[:, 1, 1]
    det = np.maximum(a * c - b * b, 1e-300)
    out = np.empty_like(M, dtype=np.float64)
    out[:, 0, 0], out[:, 1, 1] = c / det, a / det
    out[:, 0, 1] = out[:, 1, 0] = -b / det
    return out


def _info(info: np.ndarray | None, n: int, name: str) -> np.ndarray | None:
    if info is None:
        return None
    W = np.asarray(info, dtype=np.float64)
    if W.shape != (n, 2, 2):
        raise DshgsError(f"{name} must be [N,2,2] for N={n} matches, got {W.shape}")
    return W


def sampson_distance(F: np.ndarray, ptsA: np.ndarray, ptsB: np.ndarray,
                     infoA: np.ndarray | None = None, infoB: np.ndarray | None = None
                     ) -> np.ndarray:
    """Sampson distance [N] in pixels of each match to the epipolar geometry F.

    d = |x_B^T F x_A| / sqrt((F x_A)_1^2 + (F x_A)_2^2 + (F^T x_B)_1^2 + (F^T x_B)_2^2),
    the first-order approximation of the smallest total 2D displacement (both images
    together) that makes the match satisfy x_B^T F x_A = 0. Invariant to the scale of F.

    infoA, infoB [N,2,2] (optional): how well each point is measured in each direction
    (the aperture weight of motion/multiview/aperture.py, trace 2; the identity = isotropic).
    Then the point's error covariance is info^-1 and the distance is the Mahalanobis one,
    d = |x_B^T F x_A| / sqrt(l_B^T infoB^-1 l_B + l_A^T infoA^-1 l_A) with l_B, l_A the
    first two entries of F x_A, F^T x_B: a match on a stripe that the epipolar line crosses
    along the stripe was never measured in that direction, and its distance shrinks by as
    much. The identity gives the plain distance.
    """
    a, b = _pair(ptsA, ptsB)
    WA, WB = _info(infoA, len(a), "infoA"), _info(infoB, len(b), "infoB")
    F = np.asarray(F, dtype=np.float64)
    if WA is None and WB is None:
        return np.abs(_signed_sampson(F, _homogeneous(a), _homogeneous(b)))
    ha, hb = _homogeneous(a), _homogeneous(b)
    lB = (ha @ F.T)[:, :2]   # F x_A: d(residual)/d(x_B)
    lA = (hb @ F)[:, :2]     # F^T x_B: d(residual)/d(x_A)
    num = np.einsum("ij,ij->i", hb, ha @ F.T)
    den = np.zeros(len(a))
    for l, W in ((lA, WA), (lB, WB)):
        den += (np.einsum("ni,nij,nj->n", l, _inverse_2x2(W), l) if W is not None
                else np.einsum("ij,ij->i", l, l))
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


def homography_transfer_error(H: np.ndarray, ptsA: np.ndarray, ptsB: np.ndarray,
                              infoB: np.ndarray | None = None) -> np.ndarray:
    """|H x_A - x_B| [N] in pixels (one-sided transfer error into image B).

    infoB [N,2,2] (optional, as in sampson_distance): the error e = H x_A - x_B measured as
    sqrt(e^T infoB e), i.e. across the image structure at x_B only.
    A point that H sends to infinity gets +inf."""
    a, b = _pair(ptsA, ptsB)
    WB = _info(infoB, len(b), "infoB")
    p = _homogeneous(a) @ np.asarray(H, dtype=np.float64).T
    w = p[:, 2]
    out = np.full(len(a), np.inf)
    ok = np.abs(w) > 1e-12
    e = p[ok, :2] / w[ok, None] - b[ok]
    if WB is None:
        out[ok] = np.linalg.norm(e, axis=1)
    else:
        out[ok] = np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", e, WB[ok], e), 0.0))
    return out


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle in degrees of the rotation R_a^T R_b (0 when equal)."""
    M = np.asarray(R_a, dtype=np.float64).T @ np.asarray(R_b, dtype=np.float64)
    c = np.clip((np.trace(M) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def direction_error_deg(t_a: np.ndarray, t_b: np.ndarray) -> float:
    """Angle in degrees between two translation directions (sign matters: 180 = opposite)."""
    a = np.asarray(t_a, dtype=np.float64).reshape(3)
    b = np.asarray(t_b, dtype=np.float64).reshape(3)
    c = np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-300)
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# --------------------------------------------------------------------------- estimation


def _none(n: int) -> tuple[None, np.ndarray]:
    return None, np.zeros(n, dtype=bool)


def _best_model(models: np.ndarray, residual, threshold_px: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """cv2 may stack several 3x3 solutions; keep the one with the best MSAC score
    (sum of min(r^2, threshold^2)), i.e. most inliers, then smallest inlier residuals."""
    best, best_score, best_res = None, np.inf, None
    for k in range(models.shape[0] // 3):
        M = models[3 * k:3 * k + 3]
        res = residual(M)
        score = float(np.sum(np.minimum(res, threshold_px) ** 2))
        if score < best_score:
            best, best_score, best_res = M, score, res
    return best, best_res


def estimate_essential(ptsA: np.ndarray, ptsB: np.ndarray, K: np.ndarray,
                       threshold_px: float = 1.0, method: str = "magsac",
                       confidence: float = 0.999, max_iters: int = 10000,
                       K_b: np.ndarray | None = None, seed: int = 0, refine: bool = True
                       ) -> tuple[np.ndarray | None, np.ndarray]:
    """Essential matrix from matches with a robust solver (five-point inside RANSAC/MAGSAC),
    then (refine=True) a least-squares polish of (R, t) on the inliers.

    ptsA, ptsB:   [N,2] pixels (COLMAP convention), image A and image B.
    K:            [3,3] intrinsics of A (and of B unless K_b is given), same convention.
    threshold_px: inlier threshold in pixels (Sampson distance), also the solver's.
    method:       "magsac" (cv2.USAC_MAGSAC), "ransac" or "lmeds".
    seed:         seeds OpenCV's RNG so the result is reproducible.
    refine:       polish with `refine_relative_pose` (kept only if no inlier is lost).

    Returns (E [3,3] float64 with |E| = sqrt(2), or None; inlier_mask [N] bool, Sampson
    distance under F = K_B^-T E K_A^-1 below threshold_px). With fewer than 5 matches or
    no solution: (None, all False).
    """
    a, b = _pair(ptsA, ptsB)
    Ka = _intrinsics(K)
    Kb = Ka if K_b is None else _intrinsics(K_b, "K_b")
    flag = _method(method)
    if len(a) < MIN_POINTS["essential"]:
        return _none(len(a))
    # Normalise ourselves so that two different cameras work through one call; the
    # pixel threshold becomes a normalised one through the mean focal length (as cv2 does).
    na, nb = normalize_points(a, Ka), normalize_points(b, Kb)
    focal = float(np.mean([Ka[0, 0], Ka[1, 1], Kb[0, 0], Kb[1, 1]]))
    cv2.setRNGSeed(int(seed))
    E, _ = cv2.findEssentialMat(na, nb, np.eye(3), method=flag, prob=float(confidence),
                                threshold=float(threshold_px) / focal,
                                maxIters=int(max_iters))
    if E is None or E.shape[0] < 3 or not np.all(np.isfinite(E)):
        return _none(len(a))

    def residual(M):
        return sampson_distance(fundamental_from_essential(M, Ka, Kb), a, b)

    E, res = _best_model(np.asarray(E, dtype=np.float64), residual, threshold_px)
    inl = res < threshold_px
    # Polish the minimal-sample model on its inliers (twice: the inlier set can grow).
    # Up to REFINE_POINTS of them, evenly spread, are enough for 5 parameters.
    R = t = None
    for _ in range(2 if refine else 0):
        if inl.sum() < MIN_POINTS["essential"]:
            break
        idx = np.flatnonzero(inl)
        idx = idx[np.linspace(0, len(idx) - 1, min(len(idx), REFINE_POINTS)).astype(int)]
        if R is None:
            R, t, _ = relative_pose(E, a[idx], b[idx], Ka, K_b=Kb)
        R, t = refine_relative_pose(R, t, a[idx], b[idx], Ka, Kb)
        E_ref = essential_from_pose(R, t)
        res_ref = residual(E_ref)
        if np.sum(res_ref < threshold_px) < inl.sum():
            break  # never trade inliers for a lower least-squares cost
        E, inl = E_ref, res_ref < threshold_px
    E = E * (np.sqrt(2.0) / np.linalg.norm(E))
    return E, inl


def estimate_fundamental(ptsA: np.ndarray, ptsB: np.ndarray, threshold_px: float = 1.0,
                         method: str = "magsac", confidence: float = 0.999,
                         max_iters: int = 10000, seed: int = 0
                         ) -> tuple[np.ndarray | None, np.ndarray]:
    """Fundamental matrix (x_B^T F x_A = 0, pixels) for uncalibrated cameras.

    Same arguments and return as `estimate_essential` without K; F has |F| = 1.
    Needs 8 matches."""
    a, b = _pair(ptsA, ptsB)
    flag = _method(method)
    if len(a) < MIN_POINTS["fundamental"]:
        return _none(len(a))
    cv2.setRNGSeed(int(seed))
    F, _ = cv2.findFundamentalMat(a, b, flag, float(threshold_px), float(confidence),
                                  int(max_iters))
    if F is None or F.shape[0] < 3 or not np.all(np.isfinite(F)):
        return _none(len(a))
    F, res = _best_model(np.asarray(F, dtype=np.float64),
                         lambda M: sampson_distance(M, a, b), threshold_px)
    return F / np.linalg.norm(F), res < threshold_px


def estimate_homography(ptsA: np.ndarray, ptsB: np.ndarray, threshold_px: float = 2.0,
                        method: str = "magsac", confidence: float = 0.999,
                        max_iters: int = 10000, seed: int = 0
                        ) -> tuple[np.ndarray | None, np.ndarray]:
    """Homography H [3,3] (x_B ~ H x_A, pixels; H[2,2] = 1) for a plane or a camera that
    only rotates. inlier_mask: |H x_A - x_B| < threshold_px. Needs 4 matches."""
    a, b = _pair(ptsA, ptsB)
    flag = _method(method)
    if len(a) < MIN_POINTS["homography"]:
        return _none(len(a))
    cv2.setRNGSeed(int(seed))
    H, _ = cv2.findHomography(a, b, flag, float(threshold_px), maxIters=int(max_iters),
                              confidence=float(confidence))
    if H is None or not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
        return _none(len(a))
    H = np.asarray(H, dtype=np.float64) / H[2, 2]
    return H, homography_transfer_error(H, a, b) < threshold_px


def relative_pose(E: np.ndarray, ptsA: np.ndarray, ptsB: np.ndarray, K: np.ndarray,
                  inliers: np.ndarray | None = None, K_b: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decompose E into the one of its four (R, t) that puts the matches in front of both
    cameras (cv2.recoverPose's cheirality test).

    inliers: optional [N] bool, matches to use (e.g. the mask of `estimate_essential`).
    Returns (R [3,3], t [3] unit, inliers [N] bool: the used matches that pass the
    cheirality test), with x_B = R x_A + t.
    """
    a, b = _pair(ptsA, ptsB)
    Ka = _intrinsics(K)
    Kb = Ka if K_b is None else _intrinsics(K_b, "K_b")
    use = np.ones(len(a), dtype=bool) if inliers is None else np.asarray(inliers, bool)
    if use.shape != (len(a),):
        raise DshgsError(f"inliers must be a [N] bool mask with N = {len(a)}, "
                         f"got shape {use.shape}")
    na, nb = normalize_points(a, Ka), normalize_points(b, Kb)
    mask = use.astype(np.uint8).reshape(-1, 1)
    _, R, t, mask = cv2.recoverPose(np.asarray(E, dtype=np.float64), na, nb, np.eye(3),
                                    mask=mask)
    t = t.reshape(3)
    return R, t / max(np.linalg.norm(t), 1e-300), mask.reshape(-1) > 0


def refine_relative_pose(R: np.ndarray, t: np.ndarray, ptsA: np.ndarray, ptsB: np.ndarray,
                         K: np.ndarray, K_b: np.ndarray | None = None, iters: int = 10,
                         huber_px: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on the 5 degrees of freedom of (R, t direction) minimising the
    Huber loss (scale `huber_px`) of the Sampson distances (pixels) of the given matches,
    which should be the inliers (the Huber loss keeps the few wrong ones near the
    threshold from pulling the fit).

    The robust solvers return a model fitted to a minimal sample (OpenCV's RANSAC and
    MAGSAC do not polish it), which on clean data is off by tenths of a degree; this is
    the least-squares polish. Returns (R [3,3], t [3] unit)."""
    a, b = _pair(ptsA, ptsB)
    Ka = _intrinsics(K)
    Kb = Ka if K_b is None else _intrinsics(K_b, "K_b")
    ha, hb = _homogeneous(a), _homogeneous(b)
    Kai, Kbi_T = np.linalg.inv(Ka), np.linalg.inv(Kb).T
    R0 = np.asarray(R, np.float64)
    t0 = np.asarray(t, np.float64).reshape(3)
    t0 = t0 / np.linalg.norm(t0)

    def model(x, R0, t0, basis):
        dR, _ = cv2.Rodrigues(x[:3].reshape(3, 1))
        tt = t0 + basis @ x[3:]
        return R0 @ dR, tt / np.linalg.norm(tt)

    def residual(x, R0, t0, basis):
        Rx, tx = model(x, R0, t0, basis)
        return _signed_sampson(Kbi_T @ skew(tx) @ Rx @ Kai, ha, hb)

    def cost(r):  # Huber
        q = np.abs(r)
        return float(np.sum(np.where(q <= huber_px, 0.5 * q * q, huber_px * (q - 0.5 * huber_px))))

    lam = 1e-3
    for _ in range(int(iters)):
        # tangent basis of the unit sphere at t0
        basis = np.linalg.svd(t0.reshape(1, 3))[2][1:].T  # [3,2], orthogonal to t0
        x0 = np.zeros(5)
        raw0 = residual(x0, R0, t0, basis)
        cost0 = cost(raw0)
        # IRLS: Huber weights from the current residuals, fixed for this step
        sw = np.sqrt(np.minimum(1.0, huber_px / np.maximum(np.abs(raw0), 1e-300)))
        r0 = sw * raw0
        J = np.empty((len(r0), 5))
        for k in range(5):
            step = np.zeros(5)
            step[k] = 1e-7
            J[:, k] = sw * (residual(step, R0, t0, basis)
                            - residual(-step, R0, t0, basis)) / 2e-7
        JtJ, Jtr = J.T @ J, J.T @ r0
        improved = False
        for _ in range(10):
            dx = np.linalg.solve(JtJ + lam * np.diag(np.diag(JtJ) + 1e-12), -Jtr)
            if cost(residual(dx, R0, t0, basis)) < cost0:
                R0, t0 = model(dx, R0, t0, basis)
                lam = max(lam / 10, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved or np.linalg.norm(dx) < 1e-12:
            break
    return R0, t0
