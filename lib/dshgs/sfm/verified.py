"""Masks and poses refine each other (stage 04): masks -> SfM -> multi-view verification ->
new masks -> SfM again when the masks changed enough -> the final masks and poses.

    out = reconstruct_verified(frames, camera, params, work, first_masks_dir, id_maps, pairs, log)
    out.result       the SfmResult kept (the second SfM's when it ran and registered as many)
    out.masks        list of bool [H,W]: the final dynamic masks (stage 04 writes masks/)
    out.report       verify.json: the noise model, per-region rows, what changed, timings

The first pass is stage 03's two-view test; with `verify` false (the paper profile) the final
masks are stage 03's, unchanged, and the report says why. When the camera does not translate
(fixed / rotation modes) the verification runs only with `verify_turning` (off: it cost J on
the DAVIS clips of those modes). Then each track is fitted as a direction (triangulate.py)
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

from .. import io
from .reconstruction import SfmResult, reconstruct
from .aperture import aperture_weights
from .tracks import chain_tracks
from .verify import VERIFY_DEFAULTS, VerifyReport, verify_regions

TRANSLATING_MODES = ("incremental", "global", "known")
# bundle adjustment after the verified masks dropped observations: COLMAP's mapper defaults
# (filter_max_reproj_error 4 px, filter_min_tri_angle 1.5 deg, ba_global_max_num_iterations 50)
# and a wall-clock cap on the solver, so that a degenerate model cannot hold the stage
BA_MAX_REPROJ_PX, BA_MIN_TRI_ANGLE_DEG, BA_MAX_ITERATIONS, BA_MAX_SECONDS = 4.0, 1.5, 50, 300.0
BA_MAX_DIRECT_IMAGES = 150  # more registered frames: the iterative Schur solver (COLMAP: 1000)


def verify_applies(mode: str, params: dict) -> bool:
    """Whether the multi-view test runs for an SfM of this mode: always for a translating
    camera, with `verify_turning` for one that does not (fixed / rotation)."""
    return mode in TRANSLATING_MODES or bool({**VERIFY_DEFAULTS, **params}["verify_turning"])


@dataclass
class VerifiedSfm:
    result: SfmResult
    masks: list[np.ndarray]
    report: dict


def sfm_params(params: dict) -> dict:
    """The params reconstruct() takes (the verify_* keys removed)."""
    return {k: v for k, v in params.items() if k not in VERIFY_DEFAULTS}


def read_masks(folder: Path, n: int) -> list[np.ndarray]:
    return [io.read_mask(Path(folder) / f"{t:05d}.png") for t in range(n)]


def write_masks(folder: Path, masks: list[np.ndarray]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for t, m in enumerate(masks):
        io.write_mask(folder / f"{t:05d}.png", m)


def point_regions(rec, id_maps, names: list[str], scale_xy) -> tuple[np.ndarray, np.ndarray]:
    """(xyz [M,3], region [M]): each SfM point and the stage-01 instance most of its
    observations fall on (0 when none)."""
    index = {name: t for t, name in enumerate(names)}
    pid_list = list(rec.points3D.keys())
    row = {pid: k for k, pid in enumerate(pid_list)}
    xyz = np.array([rec.points3D[pid].xyz for pid in pid_list], np.float64).reshape(-1, 3)
    votes: list[tuple[np.ndarray, np.ndarray]] = []
    for image in rec.images.values():
        if not image.has_pose or image.name not in index:
            continue
        obs = image.get_observation_points2D()
        if len(obs) == 0:
            continue
        xy = np.array([o.xy for o in obs], np.float64)
        ids = np.array([row[o.point3D_id] for o in obs], np.int64)
        idm = np.asarray(id_maps[index[image.name]])
        h, w = idm.shape
        c = np.clip(np.floor(xy[:, 0] * scale_xy[0]).astype(int), 0, w - 1)
        r = np.clip(np.floor(xy[:, 1] * scale_xy[1]).astype(int), 0, h - 1)
        votes.append((ids, idm[r, c].astype(np.int64)))
    region = np.zeros(len(pid_list), np.int64)
    if votes:
        pts = np.concatenate([v[0] for v in votes])
        reg = np.concatenate([v[1] for v in votes])
        order = np.lexsort((reg, pts))
        pts, reg = pts[order], reg[order]
        # the most frequent region per point: count runs of (point, region)
        key_change = np.r_[True, (pts[1:] != pts[:-1]) | (reg[1:] != reg[:-1])]
        starts = np.flatnonzero(key_change)
        run_len = np.diff(np.r_[starts, len(pts)])
        run_pt, run_reg = pts[starts], reg[starts]
        best = np.zeros(len(pid_list), np.int64)
        for p_, r_, n_ in zip(run_pt, run_reg, run_len):
            if n_ > best[p_]:
                best[p_], region[p_] = n_, r_
    return xyz, region


def apply_verdicts(first: list[np.ndarray], id_maps, verdicts: dict[int, str]) -> list[np.ndarray]:
    """Stage 03's masks with verified-dynamic regions added and verified-static regions
    removed (at the frames' resolution; the id maps are upsampled, nearest)."""
    dyn = np.array([k for k, v in verdicts.items() if v == "dynamic"], np.int64)
    sta = np.array([k for k, v in verdicts.items() if v == "static"], np.int64)
    out = []
    for m, idm in zip(first, id_maps):
        idm = np.asarray(idm)
        H, W = m.shape
        if idm.shape != (H, W):
            idm = cv2.resize(idm.astype(np.float32), (W, H), interpolation=cv2.INTER_NEAREST
                             ).astype(np.int64)
        new = m.copy()
        if len(sta):
            new &= ~np.isin(idm, sta)
        if len(dyn):
            new |= np.isin(idm, dyn)
        out.append(new)
    return out


def fine_verdicts(rep: VerifyReport, id_maps, image, n_frames: int, size, params: dict
                  ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(dynamic, static) bool [h,w] per frame: stage 03's fine candidates (an instance's
    part inside one SLIC superpixel, fine.py) judged by the verification's tracks instead of
    two-view matches: the share of the tracks seen in a candidate that pass every test,
    shrunk towards its instance's share over +-window frames, under 1 - dynamic_frac is
    dynamic; a candidate whose own tracks (>= 5) pass at least 1 - static_frac is static.
    Superpixel size, window, shrink and gate are stage 03's (one definition of a region)."""
    from ..classify.fine import fine_masks
    from ..classify.params import DEFAULTS as C03

    W, H = size
    h, w = np.asarray(id_maps[0]).shape
    sides: list[list] = [[] for _ in range(n_frames)]
    # group the observations by frame once (a stable sort keeps each frame's row-major order),
    # not one scan of every track per frame
    n_i, l_i = np.nonzero(rep.valid)
    frame = rep.frame[n_i, l_i]
    order = np.argsort(frame, kind="stable")
    n_i, l_i, frame = n_i[order], l_i[order], frame[order]
    bounds = np.searchsorted(frame, np.arange(n_frames + 1))
    for f in range(n_frames):
        a, b = bounds[f], bounds[f + 1]
        if b > a:
            sides[f].append((rep.xy[n_i[a:b], l_i[a:b]], ~rep.fails[n_i[a:b]]))
    n_ids = int(max(int(np.asarray(m).max(initial=0)) for m in id_maps)) + 1
    dyn, _, _, sure = fine_masks(
        id_maps, sides, n_ids, image, (w / W, h / H), superpixel_px=int(C03["superpixel_px"]),
        window=int(C03["window"]), shrink=float(C03["shrink"]),
        tau_ratio=1.0 - float(params["verify_dynamic_frac"]), gate=float(C03["fine_gate"]),
        static_ratio=1.0 - float(params["verify_static_frac"]))
    return dyn, sure


def _at(m: np.ndarray, H: int, W: int) -> np.ndarray:
    if m.shape == (H, W):
        return m
    return cv2.resize(m.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0


def _gray(rgb: np.ndarray, W: int, H: int) -> np.ndarray:
    """A frame in grey at the tracks' size W x H."""
    g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    return g if g.shape == (H, W) else cv2.resize(g, (W, H), interpolation=cv2.INTER_AREA)


def verify_masks(result: SfmResult, first: list[np.ndarray], id_maps, pairs: list[dict],
                 params: dict, log: logging.Logger, image=None
                 ) -> tuple[list[np.ndarray], VerifyReport, dict]:
    """One verification of stage 03's masks against `result`'s poses and points. image:
    t -> RGB uint8 frame, for the fine candidates (verify_regions=fine)."""
    p = {**VERIFY_DEFAULTS, **params}
    W, H = result.size
    t0 = time.perf_counter()
    tracks = chain_tracks(pairs, id_maps, (W, H), max_len=int(p["verify_track_len"]),
                          per_start=int(p["verify_per_start"]))
    t_chain = time.perf_counter() - t0
    poses = {t: T for t, T in enumerate(result.world_to_camera) if T is not None}
    h, w = np.asarray(id_maps[0]).shape
    names = [Path(f).name for f in result.frame_files]
    if result.mode in TRANSLATING_MODES:
        points, regions = point_regions(result.reconstruction, id_maps, names, (w / W, h / H))
    else:  # a camera that does not translate: its points sit at a guessed depth, no surface
        points, regions = np.zeros((0, 3)), np.zeros(0, np.int64)
    x0 = tracks.xy[:, 0] if len(tracks) else np.zeros((0, 2))
    f0 = tracks.frame[:, 0] if len(tracks) else np.zeros(0, np.int64)
    col = np.clip(np.floor(x0[:, 0]).astype(int), 0, W - 1)
    row = np.clip(np.floor(x0[:, 1]).astype(int), 0, H - 1)
    first_dyn = np.array([first[f][r, c] for f, r, c in zip(f0, row, col)], bool)
    cam = next(iter(result.reconstruction.cameras.values()))
    t1 = time.perf_counter()
    info = None
    if float(p["verify_aperture_frac"]) > 0 and image is not None and len(tracks):
        info = aperture_weights(tracks.xy, tracks.frame, lambda f: _gray(image(f), W, H),
                                float(p["verify_aperture_frac"]) * max(W, H))
    rep = verify_regions(tracks, poses, cam, points, regions, first_dyn, (W, H), p, id_maps, info=info)
    t_test = time.perf_counter() - t1
    if p["verify_regions"] == "fine" and image is not None and rep.fails is not None:
        dyn, sure = fine_verdicts(rep, id_maps, image, len(first), (W, H), p)
        masks = [(m & ~_at(s_, H, W)) | _at(d_, H, W) for m, d_, s_ in zip(first, dyn, sure)]
    else:
        # only where the verification contradicts the first pass: where they agree, 03's
        # masks (finer than an instance: fine candidates, GrabCut edges) stay as they are
        flips = {r["id"]: r["verdict"] for r in rep.rows
                 if (r["verdict"] == "dynamic" and r["first_pass_dynamic_frac"] < 0.5)
                 or (r["verdict"] == "static" and r["first_pass_dynamic_frac"] >= 0.5)}
        masks = apply_verdicts(first, id_maps, flips)
    timings = {"chain_s": t_chain, "test_s": t_test,
               "per_frame_s": (time.perf_counter() - t0) / max(len(first), 1)}
    log.info("04_sfm verify: %d tracks (mean length %.1f), noise median %.2f px, threshold "
             "%.2f px; regions: %d dynamic, %d static, %d undecided (%.2fs)",
             rep.counts.get("tracks_used", 0), rep.counts.get("mean_length", 0),
             rep.noise.get("median_rms_px", float("nan")),
             rep.noise.get("threshold_px", float("nan")), rep.counts.get("dynamic", 0),
             rep.counts.get("static", 0), rep.counts.get("undecided", 0),
             time.perf_counter() - t0)
    return masks, rep, timings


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

    from .colmap_model import points_and_colors, poses_by_name, reprojection_report
    from .normalize import scene_normalization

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
    config = pycolmap.BundleAdjustmentConfig()
    for image in rec.images.values():
        if image.has_pose:
            config.add_image(image.image_id)
    if len(config.images) >= 2:  # a fixed gauge: the free one left every step singular
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    t0 = time.perf_counter()
    pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()
    info = {"filtered_observations": int(filtered), "ba_seconds": round(time.perf_counter() - t0, 2)}
    poses = poses_by_name(rec)
    res.world_to_camera = [poses.get(name) if T is not None else None
                           for name, T in zip(names_of(res), res.world_to_camera)]
    summary, _ = reprojection_report(rec)
    res.registration.update(summary)
    points, _ = points_and_colors(rec)
    centers = np.array([-T[:3, :3].T @ T[:3, 3] for T in res.world_to_camera if T is not None])
    res.normalization = scene_normalization(centers.reshape(-1, 3), points)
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


def reconstruct_focal_retries(frames, camera: dict, sp: dict, work: Path, masks_dir,
                              log: logging.Logger, focal_init: float | None = None):
    """reconstruct() with a guessed K initialised at `focal_init` (px; stage 03's focal
    self-calibration) when given; when too few frames register with a guessed K, again from
    the other initial focals of FOCAL_RETRIES (the mapper ladder of each attempt included),
    keeping the first that succeeds. Returns (result, attempts)."""
    from ..errors import DshgsError

    known = camera.get("K_source") == "source" and camera.get("K") is not None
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
            res = reconstruct(frames, cam, sp, work / f"focal_{k}", masks_dir, log)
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


def reconstruct_verified(frames: list[Path], camera: dict, params: dict, work: Path,
                         first_masks_dir: Path | None, id_maps, pairs: list[dict] | None,
                         log: logging.Logger | None = None, focal_init: float | None = None
                         ) -> VerifiedSfm:
    """Stage 04 with the multi-view verification (see the module docstring). focal_init:
    stage 03's self-calibrated focal (px), the initial focal of a guessed K."""
    log = log or logging.getLogger("dshgs.sfm")
    p = {**VERIFY_DEFAULTS, **params}
    sp = sfm_params(p)
    work = Path(work)
    t0 = time.perf_counter()
    res, attempts = reconstruct_focal_retries(frames, camera, sp, work / "pass1",
                                              first_masks_dir, log, focal_init)
    camera = with_focal(camera, attempts[-1]["focal_init_px"]) \
        if attempts[-1]["focal_init_px"] else camera
    t_sfm1 = time.perf_counter() - t0
    n = len(frames)
    H, W = res.size[1], res.size[0]
    first = read_masks(first_masks_dir, n) if first_masks_dir is not None else \
        [np.zeros((H, W), bool) for _ in range(n)]
    report: dict = {"enabled": bool(p["verify"]), "first_sfm_s": t_sfm1,
                    "focal_attempts": attempts}
    why_not = None
    if not p["verify"]:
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
                                       image=lambda t: io.read_image(frames[t]))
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
    elif change < float(p["verify_remap_change"]):
        report["kept"] = "first"
        log.info("04_sfm verify: masks changed %.1f%% (< %.0f%%): poses kept", 100 * change,
                 100 * float(p["verify_remap_change"]))
    elif res.registration["registered"] < n:
        # frames are missing: the verified masks may let the mapper link them, re-map
        mdir = work / "masks_verified"
        write_masks(mdir, masks)
        t1 = time.perf_counter()
        # a guessed K the first pass had to hold stays held (its refinement came out bogus)
        res2 = reconstruct(frames, camera, sp, work / "pass2", mdir, log,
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
                                            int(sp.get("mask_dilate_px", 4)))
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
    return VerifiedSfm(final, masks, report)
