"""Which background motion model explains a frame pair, and which matches it accepts.

A pair is one of:
  "essential"    a moving camera with parallax: matches are consistent when their Sampson
                 distance to the epipolar geometry (E with K) is under `threshold_px`;
  "fundamental"  the same without K (F estimated directly, pixels);
  "homography"   a fixed camera or a pure rotation (or a planar background): one
                 homography explains the background, E is ill-posed (any E fits points that do
                 not move), so matches are consistent when their transfer error
                 |H x_A - x_B| is under `threshold_px`. This is stricter than the epipolar test
                 (two constraints per match instead of one), which is why it is used whenever
                 the homography explains the background as well as the epipolar model does;
  "unusable"     too few matches, or no model found: the pair contributes nothing.

Limitation shared by every epipolar test: a match that moves along its epipolar line
(e.g. an object moving parallel to the camera's translation, like a car followed by the
camera) is consistent with *some* depth and is counted as static. Only the homography path,
or a depth prior, could see it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ...geometry import epipolar as ep
from ...geometry.intrinsics import guess_K  # noqa: F401  (classify.guess_K)


@dataclass
class PairModel:
    """The background model of one pair.

    kind:       "essential" | "fundamental" | "homography" | "unusable".
    consistent: bool [N], True where the match agrees with the background model.
    residual_px: float [N] pixels (Sampson distance, or homography transfer error; across the
                image structure when aperture weights are given): what `consistent`
                thresholds; inf when unusable.
    reason:     one line saying why this model was chosen (goes to the log and scores).
    stats:      small numbers behind the decision (inlier counts, median parallax, ...).
    """

    kind: str
    consistent: np.ndarray
    residual_px: np.ndarray
    reason: str
    stats: dict = field(default_factory=dict)

    @property
    def usable(self) -> bool:
        return self.kind != "unusable"


def _safe(fn, *args, **kw):
    """Run an estimator; OpenCV's minimal solvers assert on exactly degenerate input (e.g. a
    fixed camera: every match has zero motion), which means "no model" here."""
    try:
        return fn(*args, **kw)
    except cv2.error:
        return None, None


REFIT_POINTS = 800  # inliers (evenly spread) of the LMedS re-fit: LMedS cost grows with N


def _refine(M, ptsA, ptsB, threshold_px, fit, to_F):
    """One local re-fit on the inliers (least median of squares): RANSAC and MAGSAC both
    return, now and then, a model that keeps only ~90 % of the true inliers under a tight
    threshold; re-fitting on their inliers recovers them. Kept only when it accepts more."""
    if M is None:
        return None
    inl = ep.sampson_distance(to_F(M), ptsA, ptsB) < threshold_px
    if inl.sum() < 16:
        return M
    sub = np.flatnonzero(inl)
    sub = sub[np.linspace(0, len(sub) - 1, min(len(sub), REFIT_POINTS)).astype(int)]
    M2 = fit(ptsA[sub], ptsB[sub])
    if M2 is None:
        return M
    inl2 = ep.sampson_distance(to_F(M2), ptsA, ptsB) < threshold_px
    return M2 if inl2.sum() > inl.sum() else M


def fit_pair_model(ptsA: np.ndarray, ptsB: np.ndarray, K: np.ndarray | None, *,
                   threshold_px: float = 1.5, method: str = "magsac", min_matches: int = 30,
                   homography_explains: float = 0.9, still_px: float = 0.75,
                   min_parallax_px: float = 1.0, adaptive_k: float = 3.0,
                   min_threshold_px: float = 0.3, max_iters: int = 5000,
                   fit_points: int = 2000, max_threshold_px: float | None = None,
                   parallax_quantile: float = 0.0, parallax_factor: float = 1.5,
                   infoA: np.ndarray | None = None, infoB: np.ndarray | None = None,
                   motion_bins: int = 1, bin_matches: int = 50) -> PairModel:
    """Pick the background model of a pair and mark the matches it accepts.

    ptsA, ptsB:  [N,2] pixels (COLMAP convention) in the two frames.
    K:           [3,3] intrinsics, or None to estimate a fundamental matrix instead.
    threshold_px: inlier threshold (pixels) of every model while fitting (the largest).
    min_matches: fewer matches than this -> "unusable" (nothing is guessed from them).
    homography_explains: the pair is degenerate (fixed camera / pure rotation) when a
                 homography accepts at least this fraction of the matches the epipolar model
                 accepts (then the parallax is too small for E to mean anything).
    min_parallax_px: the pair is degenerate when the median displacement of the epipolar
                 inliers, after removing the rotation recovered from E, is under this.
    adaptive_k, min_threshold_px: the final consistency threshold is adaptive_k x the noise
                 of the inliers (see `_tight`), within [min_threshold_px, threshold_px];
                 adaptive_k = 0 keeps threshold_px.
    max_threshold_px: the adaptive threshold's upper bound (default threshold_px). The
                 matcher's noise is in pixels whatever the image size, so a caller that
                 scales threshold_px down for small frames keeps this at the unscaled value.
    max_iters:   robust solver iterations.
    fit_points:  the models are fitted on at most this many matches (evenly spread over the
                 list, which the samplers draw in random order); every match is then judged
                 by its residual. 5000 dense matches cost ~4x the time for the same model.
    still_px:    when the median displacement of the homography's inliers is under this, the
                 camera did not move at all (reported as "fixed camera").
    infoA, infoB: [N,2,2] aperture weights of the points (motion/multiview/aperture.py), or
                 None (isotropic). The models are fitted and chosen on the plain residuals;
                 the matches are *judged* (the adaptive threshold and `consistent`) on the
                 residuals measured across the image structure only: a dense match on a
                 stripe or an edge is pinned down across it and may slide along it by
                 pixels, so its error along the stripe is no evidence of motion (a static
                 box face seen at a grazing angle, its texture squeezed into stripes, was
                 called dynamic on the synth openair and still scenes).
    motion_bins, bin_matches: epipolar pairs: the adaptive threshold per quantile bin of the
                 matches' image motion |x_B - x_A| (each bin from its own inliers, at least
                 `bin_matches`, else the pair's threshold), as 04 bins its noise: a dense
                 matcher errs more where the image moves more (the near floor moving 30 px
                 is matched less precisely than the far wall), and one threshold at the
                 pair's typical noise calls the near floor dynamic. 1 = one threshold.
    """
    ptsA = np.asarray(ptsA, np.float64).reshape(-1, 2)
    ptsB = np.asarray(ptsB, np.float64).reshape(-1, 2)
    n = len(ptsA)
    inf = np.full(n, np.inf)
    none = np.zeros(n, bool)
    if n < max(min_matches, 8):
        return PairModel("unusable", none, inf, f"too few matches ({n} < {max(min_matches, 8)})",
                         {"matches": n})

    allA, allB = ptsA, ptsB
    if n > fit_points > 0:
        sub = np.linspace(0, n - 1, fit_points).astype(int)
        ptsA, ptsB = ptsA[sub], ptsB[sub]
    if K is not None:
        E, _ = _safe(ep.estimate_essential, ptsA, ptsB, K, threshold_px, method,
                     max_iters=max_iters)
        E = _refine(E, ptsA, ptsB, threshold_px,
                    lambda a, b: _safe(ep.estimate_essential, a, b, K, threshold_px, "lmeds",
                                                refine=False)[0],
                    lambda M: ep.fundamental_from_essential(M, K))
        F = None if E is None else ep.fundamental_from_essential(E, K)
        epi_kind = "essential"
    else:
        F, _ = _safe(ep.estimate_fundamental, ptsA, ptsB, threshold_px, method,
                     max_iters=max_iters)
        F = _refine(F, ptsA, ptsB, threshold_px,
                    lambda a, b: _safe(ep.estimate_fundamental, a, b, threshold_px, "lmeds")[0],
                    lambda M: M)
        epi_kind = "fundamental"
    H, _ = _safe(ep.estimate_homography, ptsA, ptsB, threshold_px, method,
                 max_iters=max_iters)
    ptsA, ptsB = allA, allB  # from here on: every match
    aniso = infoA is not None or infoB is not None

    def judged_epi(M_F):  # the residual a match is judged on (across the image structure)
        return ep.sampson_distance(M_F, ptsA, ptsB, infoA, infoB)

    epi_res = ep.sampson_distance(F, ptsA, ptsB) if F is not None else inf
    h_res = ep.homography_transfer_error(H, ptsA, ptsB) if H is not None else inf
    epi_in = epi_res < threshold_px
    h_in = h_res < threshold_px
    n_epi, n_h = int(epi_in.sum()), int(h_in.sum())
    disp = np.linalg.norm(ptsB - ptsA, axis=1)
    still = float(np.median(disp[h_in])) if n_h else float("inf")
    stats = {"matches": n, "epipolar_inliers": n_epi, "homography_inliers": n_h,
             "median_motion_px": float(np.median(disp)), "median_h_inlier_motion_px": still}

    hi = threshold_px if max_threshold_px is None else max(max_threshold_px, threshold_px)
    if n_epi < 8 and n_h < 8:
        return PairModel("unusable", none, inf, "no background model found (fewer than 8 inliers)",
                         stats)
    # Parallax left after removing the camera's rotation: a fixed or purely rotating camera
    # leaves none, and then E is ill-posed (any translation fits the background, so E can
    # also absorb a coherently moving object). Needs K (the rotation comes from E).
    parallax = float("inf")
    if K is not None and E is not None and n_epi >= 8:
        try:
            R, _, _ = ep.relative_pose(E, ptsA, ptsB, K, inliers=epi_in)
        except cv2.error:
            R = np.eye(3)
        Hr = K @ R @ np.linalg.inv(K)  # the homography of the rotation alone
        parallax = float(np.median(ep.homography_transfer_error(Hr, ptsA[epi_in], ptsB[epi_in])))
    stats["median_parallax_px"] = parallax
    if parallax < min_parallax_px or n_h >= homography_explains * max(n_epi, 1) or n_epi < 8:
        if still < still_px:
            why = f"fixed camera: homography inliers move {still:.2f} px (median)"
        elif parallax < min_parallax_px:
            why = f"pure rotation: median parallax {parallax:.2f} px after removing the rotation"
        else:
            why = (f"planar background: homography explains {n_h} matches, "
                   f"epipolar {n_epi}")
        if aniso and H is not None:
            h_res = ep.homography_transfer_error(H, ptsA, ptsB, infoB)
            h_in = h_res < threshold_px
        thr = _tight(h_res, h_in, adaptive_k, min_threshold_px, hi)
        if parallax_quantile > 0 and np.isfinite(h_res).any():
            # the homography leaves the static scene's parallax as residual (a camera that
            # translates a little in a 3D scene): tolerate the residual level of most of
            # the frame, so that only what moves unlike most of it stands out
            thr = max(thr, parallax_factor * float(np.quantile(h_res[np.isfinite(h_res)],
                                                               parallax_quantile)))
        stats["threshold_px"] = thr
        return PairModel("homography", h_res < thr, h_res,
                         why + f"; classifying by homography residual < {thr:.2f} px", stats)
    if aniso:
        epi_res = judged_epi(F)
        epi_in = epi_res < threshold_px
    thr = _tight(epi_res, epi_in, adaptive_k, min_threshold_px, hi)
    if thr != threshold_px:  # re-fit on the matches the adapted threshold keeps
        to_F = (lambda M: ep.fundamental_from_essential(M, K)) if K is not None else (lambda M: M)
        fit = ((lambda a, b: _safe(ep.estimate_essential, a, b, K, thr, "lmeds",
                                            refine=False)[0])
               if K is not None else
               (lambda a, b: _safe(ep.estimate_fundamental, a, b, thr, "lmeds")[0]))
        M2 = _refine(E if K is not None else F, ptsA, ptsB, thr, fit, to_F)
        epi_res = judged_epi(to_F(M2))
    stats["threshold_px"] = thr
    per_match = thr
    binned = _tight_by_motion(epi_res, epi_res < threshold_px, disp, thr, motion_bins, bin_matches,
                              adaptive_k, min_threshold_px, hi)
    if binned is not None:
        per_match, stats["threshold_px_by_motion"] = binned
    cons = epi_res < per_match
    return PairModel(epi_kind, cons, epi_res,
                     f"{epi_kind} matrix: {int(cons.sum())}/{n} consistent under {thr:.2f} px "
                     f"(homography {n_h}, parallax {parallax:.1f} px)", stats)


def _tight_by_motion(res: np.ndarray, inliers: np.ndarray, disp: np.ndarray, thr: float,
                     bins: int, min_matches: int, k: float, lo: float, hi: float):
    """(threshold [N] per match, [{"motion_px_from", "threshold_px"}] per bin) with the
    adaptive threshold (_tight) of each quantile bin of the image motion `disp` [N], from
    the bin's own inliers, never under the pair's `thr`: the bins are there to discount the
    matcher's larger errors where the image moves more, not to find motion the pair's own
    noise did not show (stricter low-motion bins called 3 more static regions of the synth
    courtyard dynamic); a bin with fewer than `min_matches` inliers keeps `thr`. None
    when binning is off (bins <= 1, k = 0) or too few matches for two bins."""
    nb = min(int(bins), int(inliers.sum()) // max(int(min_matches), 1))
    if k <= 0 or nb <= 1:
        return None
    edges = np.quantile(disp[inliers], np.linspace(0, 1, nb + 1)[1:-1])
    b_all = np.digitize(disp, edges)
    out = np.full(len(res), float(thr))
    rows = []
    for b in range(nb):
        sel = b_all == b
        t_b = _tight(res[sel], inliers[sel], k, lo, hi) if (inliers & sel).sum() >= min_matches else thr
        t_b = max(t_b, float(thr))  # a bin only widens the pair's threshold (see above)
        out[sel] = t_b
        rows.append({"motion_px_from": 0.0 if b == 0 else float(edges[b - 1]), "threshold_px": t_b})
    return out, rows


def _tight(res: np.ndarray, inliers: np.ndarray, k: float, lo: float, hi: float) -> float:
    """Inlier threshold from the inliers' own noise: k sigma, sigma estimated from their
    median residual (|N(0, s)| has median 0.6745 s), clipped to [lo, hi]. A loose fixed
    threshold lets a slowly moving object pass; the matcher's noise sets the scale."""
    if k <= 0 or inliers.sum() < 8:
        return hi
    sigma = float(np.median(res[inliers])) / 0.6745
    return float(np.clip(k * sigma, lo, hi))
