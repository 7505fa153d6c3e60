"""The mask refinement of the multi-view test: 04's verdicts per region turned into new
dynamic masks (stage 03's masks, with the regions the verification contradicts flipped).

    masks, report, timings = verify_masks(result, first, id_maps, pairs, cfg, log, image)

The loop that alternates this with SfM (re-map or re-adjust when the masks changed) is
stage 04's: dshgs.sfm.verified.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

import cv2
import numpy as np

from ...errors import DshgsError
from ...sfm.config import SfmConfig
from ..twoview.config import ClassifyConfig
from ..twoview.fine import fine_masks
from .aperture import aperture_weights, gray_at
from .tracks import chain_tracks
from .verify import VerifyReport, verify_regions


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


def fine_verdicts(rep: VerifyReport, id_maps, image, n_frames: int, size, cfg: SfmConfig,
                  regions: ClassifyConfig
                  ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(dynamic, static) bool [h,w] per frame: stage 03's fine candidates (an instance's
    part inside one SLIC superpixel, fine.py) judged by the verification's tracks instead of
    two-view matches: the share of the tracks seen in a candidate that pass every test,
    shrunk towards its instance's share over +-window frames, under 1 - dynamic_frac is
    dynamic; a candidate whose own tracks (>= 5) pass at least 1 - static_frac is static.
    Superpixel size, window, shrink and gate are the ones stage 03 ran with (`regions`, read
    from its artifact): one definition of a region."""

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
        id_maps, sides, n_ids, image, (w / W, h / H), superpixel_px=regions.superpixel_px,
        window=regions.window, shrink=regions.shrink,
        tau_ratio=1.0 - cfg.verify_dynamic_frac, gate=regions.fine_gate,
        static_ratio=1.0 - cfg.verify_static_frac)
    return dyn, sure


def _at(m: np.ndarray, H: int, W: int) -> np.ndarray:
    if m.shape == (H, W):
        return m
    return cv2.resize(m.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0


def verify_masks(result, first: list[np.ndarray], id_maps, pairs: list[dict], cfg: SfmConfig,
                 log: logging.Logger, image=None, translating: bool = True,
                 regions: ClassifyConfig | None = None
                 ) -> tuple[list[np.ndarray], VerifyReport, dict]:
    """One verification of stage 03's masks against the poses and points of `result` (an
    sfm.SfmResult: size, world_to_camera, frame_files, reconstruction). translating: the
    camera translates (its points lie on surfaces); else only the reprojection test speaks.
    image: t -> RGB uint8 frame, for the aperture weights and the fine candidates
    (verify_regions=fine, judged with `regions`, the config stage 03 ran with)."""
    p = cfg
    W, H = result.size
    t0 = time.perf_counter()
    tracks = chain_tracks(pairs, id_maps, (W, H), max_len=int(p.verify_track_len),
                          per_start=int(p.verify_per_start))
    t_chain = time.perf_counter() - t0
    poses = {t: T for t, T in enumerate(result.world_to_camera) if T is not None}
    h, w = np.asarray(id_maps[0]).shape
    names = [Path(f).name for f in result.frame_files]
    if translating:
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
    if float(p.verify_aperture_frac) > 0 and image is not None and len(tracks):
        info = aperture_weights(tracks.xy, tracks.frame, lambda f: gray_at(image(f), W, H),
                                float(p.verify_aperture_frac) * max(W, H))
    rep = verify_regions(tracks, poses, cam, points, regions, first_dyn, (W, H), p, id_maps, info=info)
    rep.tracks = tracks
    t_test = time.perf_counter() - t1
    if p.verify_regions == "fine" and image is not None and rep.fails is not None:
        if regions is None:
            raise DshgsError("04_sfm: verify_regions=fine needs the params 03_classify ran with")
        dyn, sure = fine_verdicts(rep, id_maps, image, len(first), (W, H), p, regions)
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
