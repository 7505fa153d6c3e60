"""Masks and poses refine each other (stage 04): masks -> SfM -> multi-view verification ->
new masks -> SfM again when the masks changed enough -> the final masks and poses.

    out = reconstruct_verified(frames, camera, cfg, work, first_masks_dir, id_maps, pairs, log)
    out.result       the SfmResult kept (the second SfM's when it ran and registered as many)
    out.masks        list of bool [H,W]: the final dynamic masks (stage 04 writes masks/)
    out.report       verify.json: the noise model, per-region rows, what changed, timings

The verdict and the new masks are dshgs.motion.multiview's (refine.verify_masks); this
module is the SfM side of the loop: what is re-mapped or re-adjusted when the masks change.
The first pass is stage 03's two-view test; with `verify` false (the paper profile) the final
masks are stage 03's, unchanged, and the report says why. When the camera does not translate
(fixed / rotation modes) the verification runs only with `verify_turning` (off by default:
bench/results/motion.md). Then each track is fitted as a direction (triangulate.py)
and only the reprojection test can speak: a static point's rays meet one direction, a
mover's stray from it over the track even where each pair of neighbours passed 03's
homography test; the poses are kept (they rest on homography inliers, robust to the movers).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .. import artifacts, io
from ..motion.multiview.refine import verify_masks
from ..motion.twoview.config import ClassifyConfig
from .config import SfmConfig
from .reconstruction import SfmResult, reconstruct

TRANSLATING_MODES = ("incremental", "global", "known")
# bundle adjustment after the verified masks dropped observations: COLMAP's mapper defaults
# (filter_max_reproj_error 4 px, filter_min_tri_angle 1.5 deg, ba_global_max_num_iterations 50)
# and a wall-clock cap on the solver, so that a degenerate model cannot hold the stage
BA_MAX_REPROJ_PX, BA_MIN_TRI_ANGLE_DEG, BA_MAX_ITERATIONS, BA_MAX_SECONDS = 4.0, 1.5, 50, 300.0
BA_MAX_DIRECT_IMAGES = 150  # more registered frames: the iterative Schur solver (COLMAP: 1000)


def verify_applies(mode: str, cfg: SfmConfig) -> bool:
    """Whether the multi-view test runs for an SfM of this mode: always for a translating
    camera, with `verify_turning` for one that does not (fixed / rotation)."""
    return mode in TRANSLATING_MODES or cfg.verify_turning


@dataclass
class VerifiedSfm:
    result: SfmResult
    masks: list[np.ndarray]
    report: dict
    rigid: dict | None = None  # rigid.json's content (fit_movers); None: no objects


def read_masks(folder: Path, n: int) -> list[np.ndarray]:
    return [io.read_mask(Path(folder) / f"{t:05d}.png") for t in range(n)]


def write_masks(folder: Path, masks: list[np.ndarray]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for t, m in enumerate(masks):
        io.write_mask(folder / f"{t:05d}.png", m)


def names_of(res: SfmResult) -> list[str]:
    return [Path(f).name for f in res.frame_files]


def drop_dynamic_observations(rec, masks: list[np.ndarray], names: list[str], dilate_px: int
                              ) -> dict:
    """Delete every observation on a pixel of the (dilated) dynamic masks from `rec`, and
    the 3D points left with fewer than 2 observations."""
    from .masks import dilate

    index = {name: t for t, name in enumerate(names)}
    n_obs = 0
    for image in list(rec.images.values()):
        if not image.has_pose or image.name not in index:
            continue
        m = dilate(masks[index[image.name]], dilate_px)
        H, W = m.shape
        for k, p2 in enumerate(image.points2D):
            if not p2.has_point3D():
                continue
            c = min(max(int(p2.xy[0]), 0), W - 1)
            r = min(max(int(p2.xy[1]), 0), H - 1)
            if m[r, c]:
                pid = p2.point3D_id
                if rec.points3D[pid].track.length() <= 2:
                    rec.delete_point3D(pid)
                else:
                    rec.delete_observation(image.image_id, k)
                n_obs += 1
    return {"observations": n_obs, "points": int(rec.num_points3D())}


def rerun_bundle_adjustment(res: SfmResult) -> dict:
    """Global bundle adjustment of `res` in place (intrinsics refined as the first SfM did),
    then its poses, reprojection statistics and normalisation brought up to date. Returns
    {"filtered_observations" (degenerate points removed first), "ba_seconds"}."""
    import pycolmap

    from .colmap_model import solve_bundle_adjustment
    from .reconstruction import sync_with_model

    rec = res.reconstruction
    # what the mapping did (_finish records it): a known K only with refine_intrinsics, a
    # guessed K unless the mapper ladder had to hold it (refining it came out bogus)
    cam = res.registration.get("camera", {})
    refine = bool(cam.get("refined", cam.get("K_source") != "source"))
    # COLMAP's own hygiene after a model changed (its mapper's filter_max_reproj_error and
    # filter_min_tri_angle): points that lost observations may be left seen from two nearby
    # frames only, whose depth the normal equations cannot fix. On the 600-frame courtyard
    # (slow camera) such a model made every Levenberg-Marquardt step fail ("Matrix not
    # positive definite", 35 s each) for 16 minutes; with the filter, the fixed gauge, the
    # stopping rule and the solver below it takes 14 s (one step: it had converged).
    filtered = pycolmap.ObservationManager(rec).filter_all_points3D(BA_MAX_REPROJ_PX, BA_MIN_TRI_ANGLE_DEG)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = refine
    opts.refine_extra_params = refine
    opts.refine_principal_point = False
    opts.print_summary = False
    so = opts.ceres.solver_options
    so.max_num_iterations = BA_MAX_ITERATIONS  # the mapper's global BA cap
    so.max_solver_time_in_seconds = BA_MAX_SECONDS
    # ceres' own stopping rule (COLMAP sets 0 and always runs every iteration): the model
    # was already adjusted once, and losing a few percent of its observations moves it little
    so.function_tolerance = 1e-6
    # points seen from most of a long clip's frames make the reduced camera system dense:
    # factorising it took 39 s a step at 600 frames, the iterative Schur solver 8 s
    opts.ceres.max_num_images_direct_sparse_cpu_solver = BA_MAX_DIRECT_IMAGES
    t0 = time.perf_counter()
    solve_bundle_adjustment(rec, opts)
    info = {"filtered_observations": int(filtered), "ba_seconds": round(time.perf_counter() - t0, 2)}
    sync_with_model(res)
    return info


def _changed(first, new) -> tuple[int, int, int]:
    added = sum(int((n & ~f).sum()) for f, n in zip(first, new))
    removed = sum(int((f & ~n).sum()) for f, n in zip(first, new))
    return added, removed, sum(int(f.sum()) for f in first)


# initial focal lengths (x the longer side) tried when a guessed K fails to register enough
# frames: a wide lens (the street camera of issue 18 is 0.67) and COLMAP's usual guess
FOCAL_RETRIES = (0.6, 1.2)


def with_focal(camera: dict, focal: float) -> dict:
    """`camera` (a source camera.json dict) with a guessed K of this focal (principal point
    at the centre); K_source stays a guess, so bundle adjustment refines it."""
    W, H = int(camera["width"]), int(camera["height"])
    return {**camera, "K": [[focal, 0.0, W / 2], [0.0, focal, H / 2], [0.0, 0.0, 1.0]],
            "K_source": camera.get("K_source") or "guess"}


def reconstruct_focal_retries(frames, camera: dict, cfg: SfmConfig, work: Path, masks_dir,
                              log: logging.Logger, focal_init: float | None = None):
    """reconstruct() with a guessed K initialised at `focal_init` (px; stage 03's focal
    self-calibration) when given; when too few frames register with a guessed K, again from
    the other initial focals of FOCAL_RETRIES (the mapper ladder of each attempt included),
    keeping the first that succeeds. Returns (result, attempts)."""
    from ..errors import DshgsError

    _, known = artifacts.known_K(camera)
    side = float(max(int(camera["width"]), int(camera["height"])))
    f0 = float(np.asarray(camera["K"])[0, 0]) if camera.get("K") is not None else 1.2 * side
    inits = [focal_init if (focal_init and not known) else f0]
    if not known:
        inits += [r * side for r in FOCAL_RETRIES if all(abs(r * side - f) > 0.1 * side
                                                             for f in inits)]
    attempts = []
    for k, f in enumerate(inits):
        cam = camera if known else with_focal(camera, f)
        try:
            res = reconstruct(frames, cam, cfg, work / f"focal_{k}", masks_dir, log)
        except DshgsError as e:
            if "registered only" not in str(e) or k + 1 == len(inits):
                raise
            attempts.append({"focal_init_px": f, "error": str(e)})
            log.warning("04_sfm: with an initial focal of %.0f px (%.2f x the longer side): %s; "
                        "trying %.0f px", f, f / side, str(e).split(";")[0], inits[k + 1])
            continue
        attempts.append({"focal_init_px": None if known else f,
                         "registered": res.registration["registered"]})
        res.registration["focal_attempts"] = attempts
        return res, attempts
    raise AssertionError("unreachable")


def reconstruct_verified(frames: list[Path], camera: dict, cfg: SfmConfig, work: Path,
                         first_masks_dir: Path | None, id_maps, pairs: list[dict] | None,
                         log: logging.Logger | None = None, focal_init: float | None = None,
                         regions: ClassifyConfig | None = None) -> VerifiedSfm:
    """Stage 04 with the multi-view verification (see the module docstring). focal_init:
    stage 03's self-calibrated focal (px), the initial focal of a guessed K. regions: the
    config stage 03 ran with (its fine candidates, for verify_regions=fine)."""
    log = log or logging.getLogger("dshgs.sfm")
    p = cfg
    work = Path(work)
    t0 = time.perf_counter()
    res, attempts = reconstruct_focal_retries(frames, camera, cfg, work / "pass1",
                                              first_masks_dir, log, focal_init)
    camera = with_focal(camera, attempts[-1]["focal_init_px"]) \
        if attempts[-1]["focal_init_px"] else camera
    t_sfm1 = time.perf_counter() - t0
    n = len(frames)
    H, W = res.size[1], res.size[0]
    first = read_masks(first_masks_dir, n) if first_masks_dir is not None else \
        [np.zeros((H, W), bool) for _ in range(n)]
    report: dict = {"enabled": p.verify, "first_sfm_s": t_sfm1,
                    "focal_attempts": attempts}
    why_not = None
    if not p.verify:
        why_not = "verify is off (the paper's two-view test alone)"
    elif first_masks_dir is None or id_maps is None or not pairs:
        why_not = "no 01/02/03 inputs to verify"
    elif not verify_applies(res.mode, p):
        why_not = (f"the camera does not translate (04 mode {res.mode}) and verify_turning is off: "
                   "stage 03's homography test stands")
    if why_not:
        log.info("04_sfm verify: skipped: %s", why_not)
        report["skipped"] = why_not
        res.registration["verify"] = {"skipped": why_not}
        return VerifiedSfm(res, first, report)
    masks, rep, timings = verify_masks(res, first, id_maps, pairs, p, log,
                                       image=lambda t: io.read_image(frames[t]),
                                       translating=res.mode in TRANSLATING_MODES, regions=regions)
    added, removed, before = _changed(first, masks)
    total_px = n * H * W
    change = (added + removed) / max(before, 0.001 * total_px)
    report.update({"noise": rep.noise, "counts": rep.counts, "regions": rep.rows,
                   "timings_s": timings,
                   "mask_change": {"added_px": added, "removed_px": removed,
                                   "first_pass_px": before, "relative": change}})
    for r in rep.rows:
        if r["verdict"] != "undecided" and (r["verdict"] == "dynamic") != (
                r["first_pass_dynamic_frac"] >= 0.5):
            log.info("04_sfm verify: region %d -> %s by %s: %s", r["id"], r["verdict"],
                     r["decided_by"], r["why"])
    final = res
    if res.mode not in TRANSLATING_MODES:
        # rotations (or the one pose) come from homography inliers, robust to the movers;
        # the verified masks change what is masked, not what those fits rest on
        report["kept"] = "first"
        log.info("04_sfm verify: masks changed %.1f%%; the camera does not translate (mode %s): "
                 "poses kept", 100 * change, res.mode)
    elif change < p.verify_remap_change:
        report["kept"] = "first"
        log.info("04_sfm verify: masks changed %.1f%% (< %.0f%%): poses kept", 100 * change,
                 100 * p.verify_remap_change)
    elif res.registration["registered"] < n:
        # frames are missing: the verified masks may let the mapper link them, re-map
        mdir = work / "masks_verified"
        write_masks(mdir, masks)
        t1 = time.perf_counter()
        # a guessed K the first pass had to hold stays held (its refinement came out bogus)
        res2 = reconstruct(frames, camera, cfg, work / "pass2", mdir, log,
                           hold_K=not res.registration.get("camera", {}).get("refined", True))
        report["second_sfm_s"] = time.perf_counter() - t1
        r1, r2 = res.registration["registered"], res2.registration["registered"]
        report["second_sfm"] = {"how": "mapper", "registered": r2, "first_registered": r1}
        if r2 >= r1:
            final = res2
            report["kept"] = "second"
        else:
            msg = (f"verified masks: the second SfM registered {r2} frames < {r1}; kept the "
                   "first poses (masks are the verified ones)")
            log.warning("04_sfm: %s", msg)
            res.registration["warnings"].append(msg)
            report["kept"] = "first"
        log.info("04_sfm verify: masks changed %.0f%% (+%d / -%d px): SfM re-run (%d -> %d "
                 "frames registered, kept the %s)", 100 * change, added, removed, r1, r2,
                 report["kept"])
    else:
        # every frame is registered: drop the observations the verified masks call dynamic
        # and re-run bundle adjustment (the mapper would find the same frames again)
        t1 = time.perf_counter()
        dropped = drop_dynamic_observations(res.reconstruction, masks, names_of(res),
                                            cfg.mask_dilate_px)
        before_err = res.registration["reprojection_error_px"]["mean"]
        ba = rerun_bundle_adjustment(res)
        report["second_sfm_s"] = time.perf_counter() - t1
        report["second_sfm"] = {"how": "bundle_adjustment", **dropped, **ba,
                                "reprojection_error_px_before": before_err,
                                "reprojection_error_px_after":
                                    res.registration["reprojection_error_px"]["mean"]}
        report["kept"] = "bundle_adjusted"
        log.info("04_sfm verify: masks changed %.0f%% (+%d / -%d px): %d observations on "
                 "verified-dynamic pixels dropped (%d points), %d more on degenerate points, "
                 "bundle adjustment re-run (%.1f s)", 100 * change, added, removed,
                 dropped["observations"], dropped["points"], ba["filtered_observations"],
                 ba["ba_seconds"])
    final.registration["verify"] = {k: report[k] for k in ("counts", "noise", "mask_change",
                                                           "timings_s", "kept")}
    return VerifiedSfm(final, masks, report, fit_movers(final, rep, cfg, log))


def fit_movers(final: SfmResult, rep, cfg: SfmConfig, log: logging.Logger) -> dict | None:
    """rigid.json's content (motion/multiview/rigid_movers.py) for the kept model `final`:
    the verification's tracks (`rep`, a VerifyReport) of every finally dynamic region, fitted
    under the kept poses, the pinhole K of its camera and the ground plane of its points under
    its cameras, fitted as the contact test fits it (the same plane when the first poses were
    kept; a re-mapped or re-adjusted model's frame moved). None when the fit is off or cannot
    run (a camera that does not translate: its points sit at a guessed depth)."""
    from ..motion.multiview.contact import ground_under_cameras
    from ..motion.multiview.rigid_movers import finally_dynamic, pinhole_tracks, rigid_objects

    why = ("rigid_fit is off" if not cfg.rigid_fit else
           f"the camera does not translate (mode {final.mode}): no depth to fit a body with"
           if final.mode not in TRANSLATING_MODES else
           "no tracks" if rep.tracks is None or len(rep.tracks) == 0 else None)
    if why:
        log.info("04_sfm rigid: skipped: %s", why)
        return None
    rec = final.reconstruction
    tracks, K = pinhole_tracks(rep.tracks, next(iter(rec.cameras.values())))
    poses = {t: T for t, T in enumerate(final.world_to_camera) if T is not None}
    # the points in the model's own order, as the verification read them (point_regions)
    points = np.array([p.xyz for p in rec.points3D.values()], np.float64).reshape(-1, 3)
    g = ground_under_cameras(points, poses, seed=cfg.seed)
    return rigid_objects(tracks, finally_dynamic(rep.rows), final.world_to_camera, K,
                         None if g is None else (g.normal, g.offset), seed=cfg.seed, log=log)
