"""A camera that does not translate: detect it from the matches, and what to do instead.

SfM needs parallax. A fixed camera (tripod) gives none, and a camera that only rotates
(panning in place) gives matches that one homography explains; COLMAP then either fails
to start or, worse, returns a model with nonsense depths. So before mapping we look at
the matches of widely spaced frame pairs:

- displacement: median distance a match moves between the two frames (pixels);
- homography share: of the matches a fundamental matrix keeps, the share one homography
  also explains within HOMOGRAPHY_PX.

A pair is "static" when its displacement is below FIXED_PX, "rotation-like" when it moves
but the homography explains nearly all of it (planar scenes look the same; a limitation).
Nearly all pairs static -> "fixed"; nearly all static or rotation-like -> "rotation";
else "general" (ordinary SfM).

Outcomes (no triangulation is possible, so the points are a depth guess, and the logs
say so): "fixed" gives every frame one shared pose; "rotation" gives rotation-only poses
chained from the pairwise homographies (R_j R_i^T = proj_SO3(K^-1 H_ij K)), with the
focal length self-calibrated from them when K is a guess.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

# Pixel thresholds are for frames of at most REFERENCE_SIDE pixels; larger frames scale them.
REFERENCE_SIDE = 640
FIXED_PX = 1.0          # median match displacement below this: the pair did not move
HOMOGRAPHY_PX = 1.5     # a match "explained" by H when its transfer error is below this
ROTATION_SHARE = 0.92   # a moving pair is rotation-like when H explains this share of matches
DECISIVE_SHARE = 0.8    # share of analysed pairs needed to call the sequence fixed / rotating
# After SfM itself failed, a median homography share this high is reason enough to fall
# back to rotation-only poses (panning shots with some distortion or a little translation).
FALLBACK_SHARE = 0.85
MIN_MATCHES = 20        # pairs with fewer raw matches are not analysed
MAX_PAIRS = 60          # analysed pairs, spread over the sequence


@dataclass
class PairMotion:
    i: int                       # frame indices (i < j)
    j: int
    matches: int
    displacement_px: float       # median over matches
    homography_share: float | None   # None for a static pair (not meaningful)
    kind: str                    # "static" | "rotation" | "parallax"


@dataclass
class MotionReport:
    verdict: str                 # "general" | "fixed" | "rotation" | "unknown"
    pairs: list[PairMotion] = field(default_factory=list)
    static_share: float = 0.0
    rotation_share: float = 0.0  # rotation-like pairs over analysed pairs
    median_homography_share: float | None = None  # over the moving pairs
    why: str = ""

    def suggests_rotation(self) -> bool:
        """Weaker evidence, for the fallback once SfM has failed."""
        return (self.static_share + self.rotation_share >= 0.5
                or (self.median_homography_share or 0.0) >= FALLBACK_SHARE)

    def to_json(self) -> dict:
        d = asdict(self)
        d["pairs"] = [asdict(p) for p in self.pairs]
        return d


@dataclass
class _Matches:
    """Raw (unverified) matches of the database, by frame index pair (i < j)."""

    xy: dict[int, np.ndarray]                     # frame index -> keypoints [n,2]
    pairs: dict[tuple[int, int], np.ndarray]      # (i, j) -> [m,2] keypoint indices


def _read_matches(database: Path, image_names: list[str]) -> _Matches:
    index = {name: k for k, name in enumerate(image_names)}
    db = pycolmap.Database.open(str(database))
    try:
        id_to_index = {im.image_id: index[im.name] for im in db.read_all_images() if im.name in index}
        xy = {k: db.read_keypoints(iid)[:, :2].astype(np.float64) for iid, k in id_to_index.items()}
        pair_ids, matches = db.read_all_matches()
    finally:
        db.close()
    pairs = {}
    for pid, m in zip(pair_ids, matches):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        if a not in id_to_index or b not in id_to_index or len(m) == 0:
            continue
        i, j = id_to_index[a], id_to_index[b]
        m = np.asarray(m, np.int64)
        pairs[(i, j) if i < j else (j, i)] = m if i < j else m[:, ::-1]
    return _Matches(xy=xy, pairs=pairs)


def _points(matches: _Matches, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    m = matches.pairs[(i, j)]
    return matches.xy[i][m[:, 0]], matches.xy[j][m[:, 1]]


def pixel_scale(size: tuple[int, int]) -> float:
    """Factor for the pixel thresholds: 1 up to REFERENCE_SIDE, then proportional."""
    return max(1.0, max(size) / REFERENCE_SIDE)


def _ransac(px: float) -> pycolmap.RANSACOptions:
    opts = pycolmap.RANSACOptions()
    opts.max_error = float(px)
    opts.random_seed = 0          # deterministic verdicts
    opts.max_num_trials = 10000
    return opts


def _inliers_F(x1: np.ndarray, x2: np.ndarray, px: float) -> np.ndarray:
    """bool [n]: matches a fundamental matrix keeps (px pixels); all False when none is found."""
    if len(x1) < 8:
        return np.zeros(len(x1), bool)
    res = pycolmap.estimate_fundamental_matrix(x1, x2, _ransac(px))
    if res is None:
        return np.zeros(len(x1), bool)
    return np.asarray(res["inlier_mask"], bool).ravel()


def _homography(x1: np.ndarray, x2: np.ndarray, px: float) -> tuple[np.ndarray | None, np.ndarray]:
    """Robust H with x2 ~ H x1 and its inlier mask [n] (threshold px pixels)."""
    if len(x1) < 8:
        return None, np.zeros(len(x1), bool)
    res = pycolmap.estimate_homography_matrix(x1, x2, _ransac(px))
    if res is None:
        return None, np.zeros(len(x1), bool)
    return np.asarray(res["H"], np.float64), np.asarray(res["inlier_mask"], bool).ravel()


def transfer_error(H: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """||H x1 - x2|| in pixels, [n]."""
    p = np.c_[x1, np.ones(len(x1))] @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        p = p[:, :2] / p[:, 2:3]
    err = np.linalg.norm(p - x2, axis=1)
    return np.where(np.isfinite(err), err, np.inf)


def _wide_pairs(matches: _Matches, n: int) -> list[tuple[int, int]]:
    """For up to MAX_PAIRS frames spread over the clip, its matched pair with the widest
    index gap (wide pairs show parallax best)."""
    by_frame: dict[int, tuple[int, int]] = {}
    for (i, j), m in matches.pairs.items():
        if len(m) < MIN_MATCHES:
            continue
        for k in (i, j):
            if k not in by_frame or (j - i) > (by_frame[k][1] - by_frame[k][0]):
                by_frame[k] = (i, j)
    frames = sorted(by_frame)
    if len(frames) > MAX_PAIRS:
        frames = [frames[int(round(t))] for t in np.linspace(0, len(frames) - 1, MAX_PAIRS)]
    return sorted({by_frame[k] for k in frames})


def analyse_motion(database: Path, image_names: list[str], size: tuple[int, int]) -> MotionReport:
    """Classify the camera motion of a matched database (see the module docstring).
    size: the frames' (W, H), which scales the pixel thresholds."""
    scale = pixel_scale(size)
    fixed_px, h_px = FIXED_PX * scale, HOMOGRAPHY_PX * scale
    matches = _read_matches(database, image_names)
    pairs = []
    for i, j in _wide_pairs(matches, len(image_names)):
        x1, x2 = _points(matches, i, j)
        disp = float(np.median(np.linalg.norm(x2 - x1, axis=1)))
        if disp < fixed_px:
            pairs.append(PairMotion(i, j, len(x1), disp, None, "static"))
            continue
        inl = _inliers_F(x1, x2, scale)
        if inl.sum() < MIN_MATCHES:
            continue
        H, _ = _homography(x1[inl], x2[inl], h_px)
        share = 0.0 if H is None else float((transfer_error(H, x1[inl], x2[inl]) < h_px).mean())
        pairs.append(PairMotion(i, j, len(x1), disp, share,
                                "rotation" if share >= ROTATION_SHARE else "parallax"))
    if len(pairs) < 2:
        return MotionReport("unknown", pairs, why=f"only {len(pairs)} frame pairs have {MIN_MATCHES}+ matches")
    static = sum(p.kind == "static" for p in pairs) / len(pairs)
    rot = sum(p.kind == "rotation" for p in pairs) / len(pairs)
    shares = [p.homography_share for p in pairs if p.homography_share is not None]
    median_share = float(np.median(shares)) if shares else None
    if static >= DECISIVE_SHARE:
        verdict, why = "fixed", (f"{static:.0%} of {len(pairs)} wide frame pairs move less than "
                                 f"{fixed_px:.1f} px: the camera does not move")
    elif static + rot >= DECISIVE_SHARE:
        verdict, why = "rotation", (f"one homography explains >= {ROTATION_SHARE:.0%} of the matches in "
                                    f"{static + rot:.0%} of {len(pairs)} wide frame pairs: the camera "
                                    "rotates in place (or films a plane)")
    else:
        verdict, why = "general", f"{1 - static - rot:.0%} of {len(pairs)} wide frame pairs show parallax"
    return MotionReport(verdict, pairs, static_share=static, rotation_share=rot,
                        median_homography_share=median_share, why=why)


# --------------------------------------------------------------------------- outcomes

# Relative rotations come from pairs at most this many frames apart (the sequential
# matcher's default overlap): wide pairs constrain the focal length and cut the drift
# (tennis: 16 px instead of 21 px off the reference homography after 23 frames vs gap 3).
ROTATION_MAX_GAP = 10


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation closest to M [3,3] in the Frobenius norm (SVD, det +1)."""
    u, _, vt = np.linalg.svd(M)
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    return (u * d) @ vt


def _normalised(H: np.ndarray, K: np.ndarray) -> np.ndarray:
    """K^-1 H K scaled to determinant 1: a rotation matrix when H is K R K^-1."""
    M = np.linalg.inv(K) @ H @ K
    det = np.linalg.det(M)
    return M / np.cbrt(det)


def pair_homographies(database: Path, image_names: list[str], size: tuple[int, int],
                      max_gap: int | None = None) -> dict[tuple[int, int], np.ndarray]:
    """Robust homography x_j ~ H x_i [3,3] for matched pairs (i < j) at most `max_gap`
    (default ROTATION_MAX_GAP) apart."""
    return {pair: H for pair, (H, _, _) in pair_homography_inliers(database, image_names, size, max_gap).items()}


def pair_homography_inliers(database: Path, image_names: list[str], size: tuple[int, int],
                            max_gap: int | None = None
                            ) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """pair_homographies with the matches each H explains: (i, j) -> (H, x_i [m,2], x_j [m,2])
    (COLMAP pixel coordinates), which the rotation-only bundle adjustment refines on."""
    max_gap = ROTATION_MAX_GAP if max_gap is None else max_gap
    h_px = HOMOGRAPHY_PX * pixel_scale(size)
    matches = _read_matches(database, image_names)
    out = {}
    for (i, j), m in matches.pairs.items():
        if j - i > max_gap or len(m) < MIN_MATCHES:
            continue
        x1, x2 = _points(matches, i, j)
        H, inl = _homography(x1, x2, h_px)
        if H is not None and inl.sum() >= MIN_MATCHES:
            out[(i, j)] = (H, x1[inl], x2[inl])
    return out


def self_calibrate_focal(homographies: list[np.ndarray], K_guess: np.ndarray) -> tuple[float, bool]:
    """Focal length (pixels) that makes the inter-frame homographies of a rotating camera
    closest to rotations (sum of ||M M^T - I||^2, M = K^-1 H K at det 1), principal point
    kept. Returns (focal, trusted); not trusted (use the guess) when the optimum lies at the
    search edge or barely beats the guess (rotations too small to tell)."""
    f0 = 0.5 * (K_guess[0, 0] + K_guess[1, 1])

    def cost(f: float) -> float:
        K = K_guess.copy()
        K[0, 0] = K[1, 1] = f
        return sum(float(np.sum((_normalised(H, K) @ _normalised(H, K).T - np.eye(3)) ** 2))
                   for H in homographies)

    grid = f0 * np.geomspace(0.25, 4.0, 81)
    costs = np.array([cost(f) for f in grid])
    k = int(np.argmin(costs))
    if k in (0, len(grid) - 1):
        return f0, False
    fine = np.geomspace(grid[k - 1], grid[k + 1], 41)
    fine_costs = np.array([cost(f) for f in fine])
    best = float(fine[int(np.argmin(fine_costs))])
    trusted = fine_costs.min() < 0.5 * cost(f0)
    return (best if trusted else f0), trusted


def chain_rotations(homographies: dict[tuple[int, int], np.ndarray], K: np.ndarray, n: int
                    ) -> list[np.ndarray | None]:
    """world_to_camera rotations [3,3] (frame 0 = identity; None: not linked) of a camera
    rotating in place: each frame averages (chordal mean) R_ij R_i over its linked,
    already placed predecessors i, where R_ij = proj_SO3(K^-1 H_ij K)."""
    R: list[np.ndarray | None] = [None] * n
    if n == 0:
        return R
    R[0] = np.eye(3)
    rel = {pair: nearest_rotation(_normalised(H, K)) for pair, H in homographies.items()}
    for j in range(1, n):
        cands = [rel[(i, j)] @ R[i] for i in range(max(0, j - ROTATION_MAX_GAP), j)
                 if (i, j) in rel and R[i] is not None]
        if cands:
            R[j] = nearest_rotation(np.sum(cands, axis=0))
    return R


def depth_guess_points(images: list[np.ndarray], static: list[np.ndarray | None], K: np.ndarray,
                       rotations: list[np.ndarray], depth: float, max_points: int
                       ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Points at a guessed depth for cameras sharing one centre (the world origin).

    images: RGB uint8 [H,W,3] of the frames that give points; static: bool [H,W] (True =
    static pixel; None = all static); rotations: their world_to_camera rotations.
    Each frame contributes a regular grid of its static pixels, back-projected to distance
    `depth` from the centre (a sphere, so that the keyframes of a rotating camera agree).
    Returns per frame (xy [n,2] pixel centres, xyz [n,3] world, rgb [n,3] uint8).
    """
    H, W = images[0].shape[:2]
    per_frame = max(1, max_points // max(len(images), 1))
    stride = max(1, int(np.ceil(np.sqrt(H * W / per_frame))))
    u, v = np.meshgrid(np.arange(stride // 2, W, stride), np.arange(stride // 2, H, stride))
    u, v = u.ravel(), v.ravel()
    Kinv = np.linalg.inv(K)
    out = []
    for img, ok, R in zip(images, static, rotations):
        keep = np.ones(len(u), bool) if ok is None else ok[v, u]
        uu, vv = u[keep], v[keep]
        xy = np.c_[uu + 0.5, vv + 0.5].astype(np.float64)      # COLMAP pixel centres
        rays = np.c_[xy, np.ones(len(xy))] @ Kinv.T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        xyz = (depth * rays) @ R                                  # R^T x, as rows
        out.append((xy, xyz, img[vv, uu].astype(np.uint8)))
    return out
