"""The dynamic classifier's entry point: instance masks + pair matches -> dynamic instances and
per-frame dynamic masks (paper §3.1, Eq. 1).

    result = classify_sequence(id_maps, pairs, K, K_known=True, image=load, cfg=ClassifyConfig(...))
    result.scores        # per instance: density, ratio, pairs_used, bias_hit, verdict, why
    result.mask(t)       # bool [H,W] cleaned dynamic mask of frame t

Decision per instance, made once from all its pairs (temporal consistency) and then written to
every frame it appears in:
  criterion "density": dynamic iff density_rel < tau_density and not in the bias set
                       (the paper's Eq. 1, density normalised by the frame's density);
  criterion "ratio":   dynamic iff ratio < tau_ratio (needs >= min_instance_matches matches,
                       else "undecided"); the bias set is not needed, low texture does not lower
                       a ratio;
  criterion "both":    dynamic iff density_rel < tau_density and (ratio < tau_ratio when there
                       are enough matches to trust it, else not in the bias set).
"undecided" instances (never seen by a usable pair, too few matches to judge) are written as
static and counted in scores.json: no evidence is not motion.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from ...errors import DshgsError
from .bias import bias_fraction_present, make_bias
from .cleanup import clean_mask
from .pair_model import PairModel, fit_pair_model
from .density import Observation, aggregate, observe
from .config import ClassifyConfig

@dataclass
class ClassifyResult:
    """scores: one dict per instance (see module docstring); pairs: one dict per pair (model,
    reason, counts, seconds); dynamic: ids called dynamic; id_maps: [T,H,W] the input."""

    scores: list[dict]
    pairs: list[dict]
    dynamic: set[int]
    id_maps: Sequence[np.ndarray]
    params: ClassifyConfig  # the config it ran with
    frame_size: tuple[int, int] = (0, 0)  # (W, H) of the frames the matches live in
    notes: list[str] = field(default_factory=list)
    fine: list | None = None  # candidates=fine: bool [h,w] per frame (see fine.py)
    focal: dict | None = None  # unknown_K=self: the self-calibration (see focal.py)

    def raw_mask(self, t: int) -> np.ndarray:
        """bool [h,w] dynamic pixels of frame t at the id maps' resolution: the union of the
        dynamic instances, or (candidates=fine) of the dynamic fine candidates."""
        if self.fine is not None:
            return self.fine[t]
        return instance_mask(self.id_maps[t], np.fromiter(self.dynamic, np.int64))

    def mask(self, t: int) -> np.ndarray:
        """bool [H,W] cleaned dynamic mask of frame t at the frames' resolution."""
        import cv2

        m = self.raw_mask(t)
        W, H = self.frame_size
        if (W, H) != (0, 0) and m.shape != (H, W):
            m = cv2.resize(m.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
        p = self.params
        return clean_mask(m, hole_px=p.hole_px, speck_px=p.speck_px,
                          sliver_px=p.sliver_px, dilate_px=p.dilate_px)


def instance_mask(id_map: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """bool [h,w]: the pixels of `id_map` whose instance id is in `ids` (int64 array)."""
    return np.isin(np.asarray(id_map), ids)


def ratio_upper(k: float, n: float, z: float) -> float:
    """Wilson score upper bound of a proportion k/n at z standard deviations: a ratio only
    counts as low when it is low beyond the chance of a few matches (small regions)."""
    if n <= 0:
        return 1.0
    if z <= 0:
        return k / n
    phat = k / n
    den = 1 + z * z / n
    centre = phat + z * z / (2 * n)
    half = z * np.sqrt(phat * (1 - phat) / n + z * z / (4 * n * n))
    return float((centre + half) / den)


def quantile_per_id(ids: list[np.ndarray], values: list[np.ndarray], n_ids: int, q: float
                    ) -> np.ndarray:
    """[n_ids]: per id, the q-quantile of its values over the frames where it is present
    (ids[f], values[f]: the ids present in sampled frame f and one value each); 0 for an id
    never present. np.nanquantile over a [frames, n_ids] table with NaN where absent gives
    the same numbers, at frames x ids memory."""
    out = np.zeros(n_ids)
    if not ids:
        return out
    ids_e, val_e = np.concatenate(ids), np.concatenate(values)
    order = np.argsort(ids_e, kind="stable")
    ids_e, val_e = ids_e[order], val_e[order]
    starts = np.flatnonzero(np.r_[True, ids_e[1:] != ids_e[:-1]]) if len(ids_e) else np.zeros(0, int)
    for a, b in zip(starts, np.r_[starts[1:], len(ids_e)]):
        out[ids_e[a]] = np.quantile(val_e[a:b], q)
    return out


def scaled_threshold(threshold_px: float, side: float, floor_px: float, W: int, H: int) -> float:
    """The models' inlier threshold at these frames: `threshold_px` is given for a frame whose
    longer side is `side` and scales with the frames' longer side, so one scene gives the same
    decisions at any resolution (parallax and object motion scale with the image; a fixed
    pixel threshold lets a homography "explain" a small image's 3D background). Never under
    the matcher's noise floor `floor_px`; side 0 keeps `threshold_px`."""
    if side <= 0 or max(W, H) <= 0:
        return threshold_px
    return max(threshold_px * max(W, H) / side, floor_px)


def decide(d, bias_hit: bool, p: ClassifyConfig) -> tuple[str, str]:
    """(verdict, why) of one instance from its InstanceDensity `d` and bias hit. With
    `bias_veto` the bias set is never dynamic, whatever the criterion (paper §3.1)."""
    verdict, why = _decide(d, bias_hit, p)
    if verdict == "dynamic" and bias_hit and p.bias_veto:
        return "static", why + "; in the bias set, so static"
    return verdict, why


def _decide(d, bias_hit: bool, p: ClassifyConfig) -> tuple[str, str]:
    """decide() before the bias veto."""
    if d.pairs_used == 0:
        return "undecided", "not seen by any usable pair"
    crit = p.criterion
    enough = d.n_all >= p.min_instance_matches
    low_d = d.density_rel < p.tau_density
    dens_txt = f"density_rel {d.density_rel:.3f} {'<' if low_d else '>='} {p.tau_density}"
    if enough:
        ub = ratio_upper(d.n_cons, d.n_all, p.ratio_z)
        low_r = ub < p.tau_ratio
        ratio_txt = (f"ratio {d.ratio:.2f} (upper bound {ub:.2f}) "
                     f"{'<' if low_r else '>='} {p.tau_ratio}")
    if crit == "density":
        if low_d and bias_hit:
            return "static", dens_txt + " but in the bias set"
        return ("dynamic" if low_d else "static"), dens_txt
    if crit == "ratio":
        if not enough:
            return "undecided", f"only {d.n_all} matches inside (< {p.min_instance_matches})"
        if low_r and not evidenced(d, p):
            return "undecided", ratio_txt + f" ({d.n_cons}/{d.n_all}), " + _unreplicated(d, p)
        return ("dynamic" if low_r else "static"), ratio_txt + f" ({d.n_cons}/{d.n_all})"
    # both
    if not low_d:
        return "static", dens_txt
    if enough:
        if low_r and not evidenced(d, p):
            return "undecided", dens_txt + "; " + ratio_txt + ", " + _unreplicated(d, p)
        return ("dynamic" if low_r else "static"), dens_txt + "; " + ratio_txt
    if bias_hit:
        return "static", dens_txt + f"; few matches ({d.n_all}) and in the bias set"
    return "dynamic", dens_txt + f"; few matches ({d.n_all}), not in the bias set"


def _aperture_sampler(image: Callable[[int], np.ndarray], W: int, H: int, sigma_px: float
                      ) -> Callable[[int, np.ndarray], np.ndarray]:
    """(t, pts [N,2] frame pixels) -> [N,2,2] aperture weights of frame t at the points
    (motion/multiview/aperture.py, as 04 weighs its tracks, but W <= I: a residual is only
    discounted along what the image did not measure, never inflated). The structure tensors of the
    last few frames are kept: the pairs of a clip slide along it, (t, t + dt) in order."""
    from functools import lru_cache

    from ..multiview.aperture import gray_at, structure_tensor, weights_at

    @lru_cache(maxsize=24)
    def tensor(t: int) -> np.ndarray:
        return structure_tensor(gray_at(image(t), W, H), sigma_px)

    return lambda t, pts: weights_at(tensor(int(t)), pts, trace2=False)


# a reading that cannot be replicated (a short-lived instance) counts when its ratio is low
# beyond chance at this many standard deviations (the Wilson bound, ratio_upper): 3 of 12
# consistent (0.25) is not (bound 0.54), 10 of 60 (0.17) is (0.28)
SINGLE_READING_Z = 2.0


def evidenced(d, p: ClassifyConfig) -> bool:
    """Whether instance density `d`'s inconsistent matches are evidence of motion: replicated
    in min_evidence_pairs independent pairs; or, for a short-lived instance that no more
    independent pairs ever saw, a ratio low beyond chance (SINGLE_READING_Z). A long-lived
    region wrong in one stretch of flow is one failure; a short-lived fragment of a mover
    (stage 01's classical ids switch on fast motion: DAVIS breakdance) has one reading only."""
    if d.replicated(p.min_evidence_pairs):
        return True
    return d.short_lived(p.min_evidence_pairs) and \
        ratio_upper(d.n_cons, d.n_all, SINGLE_READING_Z) < p.tau_ratio


def _evidenced(dens: dict, n_ids: int, p: ClassifyConfig) -> np.ndarray:
    """[n_ids] bool: the instances with evidence of motion (evidenced), the only ones whose
    fine candidates may be dynamic."""
    out = np.zeros(n_ids, bool)
    for k, d in dens.items():
        out[k] = evidenced(d, p)
    return out


def _unreplicated(d, p: ClassifyConfig) -> str:
    """Why a low ratio from too few pair sides is no verdict (decide)."""
    if d.short_lived(p.min_evidence_pairs):
        return (f"but it is one reading (seen by {d.seen_pairs} pair(s) with disjoint frame intervals) whose "
                f"ratio is not low beyond chance (Wilson bound at {SINGLE_READING_Z:g} sigma "
                f"{ratio_upper(d.n_cons, d.n_all, SINGLE_READING_Z):.2f} >= {p.tau_ratio})")
    return (f"but its inconsistent matches come from {d.evidence_pairs} of the {d.seen_pairs} pair(s) "
            f"with disjoint frame intervals that saw it (< min_evidence_pairs {p.min_evidence_pairs}; "
            f"{d.pairs_inconsistent} pair sides in all): one flow failure, not replicated evidence of motion")


def _refine_masks(masks, id_maps, image, p, progress) -> list[np.ndarray]:
    """Each frame's dynamic mask redrawn along colour edges (grabcut.py), at the id maps'
    resolution; the radii scale with it like threshold_px."""
    import cv2

    from .grabcut import grabcut_refine

    if image is None:
        raise DshgsError("03_classify: refine=grabcut needs the frames (give image=...)")
    h, w = np.asarray(id_maps[0]).shape
    side = p.threshold_side
    sure = int(round(scaled_threshold(p.refine_sure_px, side, 0.0, w, h)))
    band = max(1, int(round(scaled_threshold(p.refine_band_px, side, 0.0, w, h))))
    out = []
    for t in progress(range(len(id_maps)), total=len(id_maps), desc="refine masks"):
        m = masks[t]
        if m.any():
            img = np.asarray(image(t))[..., :3]
            if img.shape[:2] != (h, w):
                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
            m = grabcut_refine(m, img, sure_px=sure, band_px=band)
        out.append(m)
    return out


def classify_sequence(id_maps: Sequence[np.ndarray], pairs: Sequence[dict], K: np.ndarray | None,
                      *, K_known: bool, frame_size: tuple[int, int],
                      image: Callable[[int], np.ndarray] | None = None,
                      cfg: ClassifyConfig | None = None, log: logging.Logger | None = None,
                      progress=lambda it, **kw: it) -> ClassifyResult:
    """Classify every instance as dynamic or static.

    id_maps:    T arrays [h,w] of instance ids (uint32, 0 = none), one per frame.
    pairs:      dicts with i, j (frame indices) and ptsA, ptsB [N,2] float pixels in the
                frames' resolution (COLMAP convention), as in stage 02's pairs/*.npz.
    K:          [3,3] intrinsics at the frames' resolution (COLMAP convention), or None.
    K_known:    False when K is a guess or absent: then E uses a guessed K (focal = 1.2 x
                max side, logged) or, with unknown_K=fundamental, F is estimated directly.
    frame_size: (W, H) of the frames.
    image:      t -> uint8 RGB [H,W,3]; needed for the bias (bias != none).
    cfg:        the stage's params (ClassifyConfig; None: the defaults).
    """
    from .pair_model import guess_K

    log = log or logging.getLogger("dshgs.motion.twoview")
    p = cfg or ClassifyConfig()
    W, H = frame_size
    T = len(id_maps)
    if T == 0:
        raise DshgsError("03_classify: 01_sam2 gave no masks (masks/*.exr is empty); re-run 01")
    h, w = np.asarray(id_maps[0]).shape
    scale_xy = (w / W, h / H)
    notes = []
    thr_px = scaled_threshold(p.threshold_px, p.threshold_side,
                              p.min_threshold_px, W, H)
    focal_info = None
    if not K_known or K is None:
        if p.unknown_K == "fundamental":
            K_use = None
            notes.append("intrinsics unknown: fundamental matrix per pair")
        else:
            K_use = guess_K(W, H)
            how = f"a guessed K (focal {K_use[0, 0]:.1f} px = 1.2 x max side)"
            if p.unknown_K == "self":
                from .focal import self_calibrate

                focal_info = self_calibrate([(pr["ptsA"], pr["ptsB"]) for pr in pairs], W, H,
                                            thr_px)
                if focal_info.focal is not None:
                    K_use = np.array([[focal_info.focal, 0, W / 2], [0, focal_info.focal, H / 2],
                                      [0, 0, 1.0]])
                    how = (f"a self-calibrated focal {focal_info.focal:.1f} px "
                           f"({focal_info.reason})")
                else:
                    how += f"; self-calibration said nothing: {focal_info.reason}"
            notes.append(f"intrinsics unknown: essential matrix with {how}")
    else:
        K_use = np.asarray(K, np.float64)
        notes.append(f"intrinsics from the source (focal {K_use[0, 0]:.1f} px)")
    log.info(notes[-1])

    if thr_px != p.threshold_px:
        notes.append(f"inlier threshold {thr_px:.2f} px ({p.threshold_px} px at a longer side "
                     f"of {p.threshold_side}, scaled to {max(W, H)})")
        log.info(notes[-1])

    aperture = None
    if p.aperture_frac > 0:
        if image is None:
            raise DshgsError("03_classify: aperture_frac > 0 needs the frames (give image=...)")
        aperture = _aperture_sampler(image, W, H, p.aperture_frac * max(W, H))
        notes.append(f"matches judged across the image structure (aperture weights, Gaussian "
                     f"{p.aperture_frac * max(W, H):.1f} px)")

    n_ids = int(max(int(np.asarray(m).max(initial=0)) for m in id_maps)) + 1
    obs: list[Observation] = []
    sides: list[list] = [[] for _ in range(T)]  # per frame: (points, consistent) of each side
    links = []  # (i, j, ptsA, ptsB) of the usable pairs, for propagate
    reports = []
    kinds: dict[str, int] = {}
    for pr in progress(pairs, total=len(pairs), desc="classify pairs"):
        t0 = time.perf_counter()
        i, j = int(pr["i"]), int(pr["j"])
        if not (0 <= i < T and 0 <= j < T):
            raise DshgsError(f"03_classify: pair ({i},{j}) refers to a frame outside 0..{T - 1}; "
                             "02 and 01 ran on different sources, re-run both")
        ptsA = np.asarray(pr["ptsA"], np.float64).reshape(-1, 2)
        ptsB = np.asarray(pr["ptsB"], np.float64).reshape(-1, 2)
        cert = pr.get("certainty")
        if cert is not None and p.min_certainty > 0:
            # a match its matcher doubts (forward-backward disagreement, occlusion) is no
            # evidence of motion: on the synth courtyard half the static matches off by
            # > 1 px have certainty < 0.5, against 3 % of the good ones
            keep = np.asarray(cert, np.float64).reshape(-1) >= p.min_certainty
            if len(keep) == len(ptsA):
                ptsA, ptsB = ptsA[keep], ptsB[keep]
        infoA = infoB = None
        if aperture is not None:
            infoA, infoB = aperture(i, ptsA), aperture(j, ptsB)
        model: PairModel = fit_pair_model(
            ptsA, ptsB, K_use, threshold_px=thr_px, method=p.method,
            min_matches=p.min_matches,
            homography_explains=p.homography_explains,
            adaptive_k=p.adaptive_k, min_threshold_px=p.min_threshold_px,
            max_threshold_px=p.threshold_px,
            parallax_quantile=p.parallax_quantile,
            parallax_factor=p.parallax_factor, infoA=infoA, infoB=infoB,
            motion_bins=p.motion_bins)
        if model.usable:
            obs.append(observe(i, (i, j), ptsA, model.consistent, np.asarray(id_maps[i]),
                               n_ids, scale_xy))
            sides[i].append((ptsA, model.consistent))
            links.append((i, j, ptsA, ptsB))
            if p.sides == "both":
                obs.append(observe(j, (i, j), ptsB, model.consistent, np.asarray(id_maps[j]),
                                   n_ids, scale_xy))
                sides[j].append((ptsB, model.consistent))
        kinds[model.kind] = kinds.get(model.kind, 0) + 1
        reports.append({"i": i, "j": j, "model": model.kind, "reason": model.reason,
                        **model.stats, "consistent": int(model.consistent.sum()),
                        "seconds": time.perf_counter() - t0})
    summary = ", ".join(f"{v} {k}" for k, v in sorted(kinds.items()))
    notes.append(f"pairs: {summary}")
    log.info("pair models: %s", summary)
    n_h = kinds.get("homography", 0)
    if n_h and n_h >= 0.5 * len(pairs):
        msg = (f"degenerate camera motion (fixed camera or pure rotation) in {n_h}/{len(pairs)} "
               "pairs: classified by homography residual instead of epipolar error")
        notes.append(msg)
        log.info(msg)
    if kinds.get("unusable", 0):
        msg = f"{kinds['unusable']} pair(s) unusable (too few matches / no model); skipped"
        notes.append(msg)
        log.warning(msg)

    all_ids = sorted({int(k) for m in id_maps for k in np.unique(np.asarray(m)) if k != 0})
    dens = aggregate(obs, all_ids, p.ratio_quantile)

    # bias: fraction of each instance inside the bias set (a quantile over sampled frames)
    bias_frac = np.zeros(n_ids)
    bias = make_bias(p.bias, p.bias_model, list(p.bias_labels))
    if bias is not None:
        if image is None:
            raise DshgsError("03_classify: bias needs the frames (give image=...)")
        # per sampled frame, the fraction in the bias set of each id present (sparse: a
        # [frames, n_ids] table grew with frames squared, ids accumulating over a clip)
        seen_ids, seen_fracs = [], []
        for t in range(0, T, max(1, p.bias_stride)):
            present, frac = bias_fraction_present(bias(image(t)), np.asarray(id_maps[t]))
            seen_ids.append(present)
            seen_fracs.append(frac)
        # a low quantile over the frames: sky, road and water are in the bias set in every
        # frame; an object only while it passes in front of a textureless wall
        bias_frac = quantile_per_id(seen_ids, seen_fracs, n_ids, p.bias_quantile)

    bias_hit = bias_frac >= p.bias_hit_frac

    fine = None
    if p.candidates in ("fine", "union"):
        from .fine import fine_masks

        if image is None:
            raise DshgsError("03_classify: candidates=fine needs the frames (give image=...)")
        fine, dyn_area, inst_area, sure_static = fine_masks(
            id_maps, sides, n_ids, image, scale_xy, superpixel_px=p.superpixel_px,
            window=p.window, shrink=p.shrink, tau_ratio=p.tau_ratio,
            gate=p.fine_gate, static_ratio=p.union_static_ratio,
            evidenced=_evidenced(dens, n_ids, p))
        notes.append(f"fine candidates: superpixels of {p.superpixel_px} px inside each "
                     f"instance, ratio shrunk towards the instance's over +-{p.window} frames")

    scores, dynamic = [], set()
    for k in all_ids:
        d = dens[k]
        bh = bool(bias_hit[k])
        row = {"id": k, "density": d.density, "density_rel": d.density_rel,
               "ratio": d.ratio, "pairs_used": d.pairs_used,
               "pairs_inconsistent": d.pairs_inconsistent, "evidence_pairs": d.evidence_pairs,
               "seen_pairs": d.seen_pairs,
               "matches": d.n_all,
               "consistent": d.n_cons, "bias_frac": float(bias_frac[k]), "bias_hit": bh}
        verdict, why = decide(d, bh, p)
        test = f"two-view {p.criterion}"
        if fine is not None and p.candidates == "union" and verdict == "dynamic":
            row["dynamic_frac"] = 1.0
            why += " (whole track; union with the fine candidates)"
        elif fine is not None:  # the verdict summarises its fine candidates (the masks use those)
            frac = float(dyn_area[k] / max(inst_area[k], 1))
            row["dynamic_frac"] = frac
            judged = d.pairs_used and d.n_all >= p.min_instance_matches
            verdict = "dynamic" if frac >= 0.5 else ("static" if judged else "undecided")
            test = "two-view fine candidates"
            why = (f"{100 * frac:.0f}% of its pixels in dynamic fine candidates (ratio < "
                   f"{p.tau_ratio}); whole-track ratio {d.ratio:.2f} ({d.n_cons}/{d.n_all})")
            if verdict == "dynamic" and bh and p.bias_veto:
                verdict, why = "static", why + "; in the bias set, so static"
        if verdict == "dynamic":
            dynamic.add(k)
        decided_by = ("none: too few matches" if verdict == "undecided" else
                      "bias set" if verdict == "static" and "bias set" in why else test)
        scores.append({**row, "verdict": verdict, "decided_by": decided_by, "why": why})
    log.info("instances: %d dynamic of %d (criterion %s, candidates %s)", len(dynamic),
             len(all_ids), p.criterion, p.candidates)
    dyn_ids = np.fromiter(dynamic, np.int64)
    if fine is not None and p.candidates == "union" and dynamic:
        # a whole track joins its frames, except its superpixels whose own matches say they
        # are static (an instance straddling a mover and the road next to it: the road part)
        fine = [f | (instance_mask(m, dyn_ids) & ~sure)
                for f, m, sure in zip(fine, id_maps, sure_static)]
    if p.propagate and links and (dynamic or fine is not None):
        from .propagate import propagate

        base = fine if fine is not None else [instance_mask(m, dyn_ids) for m in id_maps]
        fine, added = propagate(base, links, id_maps, scale_xy, n_ids=n_ids)
        notes.append(f"propagation along the matches: {added} (frame, instance) regions added")
        log.info(notes[-1])
    if fine is not None and p.bias_veto and bias_hit.any():
        # the semantic bias set (sky, road, water...) is never dynamic, whatever its matches
        # say (paper §3.1): its superpixels leave the fine candidates too
        biased = np.flatnonzero(bias_hit)
        fine = [f & ~instance_mask(m, biased) for f, m in zip(fine, id_maps)]
    if p.refine == "grabcut" and (dynamic or fine is not None):
        masks = fine if fine is not None else [instance_mask(m, dyn_ids) for m in id_maps]
        fine = _refine_masks(masks, id_maps, image, p, progress)
        notes.append(f"masks redrawn by GrabCut (core {p.refine_sure_px} px, band "
                     f"{p.refine_band_px} px at a longer side of {p.threshold_side})")
        log.info(notes[-1])
    return ClassifyResult(scores, reports, dynamic, id_maps, p, (W, H), notes, fine,
                          focal=None if focal_info is None else vars(focal_info))
