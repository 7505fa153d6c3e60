"""The multi-view motion test: every region checked against the reconstructed static scene.

    report = verify_regions(tracks, poses, camera, points, point_regions, first_dynamic, size, cfg, id_maps)
    report.rows        one dict per region: tracks, the fraction failing each test, verdict,
                       decided_by and the numbers behind it
    report.noise       the matcher's noise measured on this clip's static tracks

Stage 03's two-view test cannot see motion along the epipolar lines (motion-notes.md). With
the poses of a first SfM, each track (>= 3 frames, tracks.py) is triangulated from all its
frames (triangulate.py) and asked three questions that need no appearance model:

  reprojection  its RMS reprojection error exceeds what static points show in this clip:
                threshold = median + k x 1.4826 MAD of the RMS of the reference tracks (those
                outside stage 03's masks), per track length and per quantile bin of the
                track's image motion (matching errors grow with it). Principled, not
                fitted: the matcher's own noise on this clip, whatever resolution or backend.
  cheirality    the point triangulates behind the cameras: inverse depth rho < -z sigma_rho.
  depth order   it lies behind the static surface it hides: rho < rho_static - z sigma_rho,
                rho_static the farthest SfM point near the track that projects onto the
                region in this frame but was observed elsewhere (static_inverse_depth). A
                point "at infinity" (rho = 0) in front of a static wall fails this too.
  contact       (contact.py) where the region meets the ground in the image, its static
                reading (carried down from its tracks to that contact) floats above the
                ground plane by more than verify_contact_float x the camera's height:
                oncoming traffic, which the three tests above cannot see (its static
                reading is nearer, not behind anything).
  visibility    depth order from the other side (occluder_visibility): the tracks of larger
                regions, static in the first pass, judged against the region's SfM points
                lie behind them, so the points are not seen where a static surface would be:
                a mover whose static reading is nearer than it is (against the camera, along
                the epipolar lines) left them there. Counted in those regions' tracks.
sigma_rho, the inverse-depth uncertainty, is sqrt(2) x threshold angle (the reprojection
threshold / focal: what a track that passes may be off by) / effective baseline
(baseline between the track's first and last cameras, perpendicular to the ray): a track
seen along the direction of travel (no parallax) can fail neither depth test.

A region (stage 01 instance) is dynamic when the lower Wilson bound (wilson_z) of its tracks'
failure rate in one test reaches `dynamic_frac` (visibility too: a mover crossing in front of a
static region fails it there; `depth_frac` for depth order and contact: a static
region can never lie behind the static scene, a mover along the epipolar lines shows it only
where its static interpretation sinks under the ground); static when the upper bound of
every rate is at most `static_frac`; otherwise (or under `min_tracks` tracks) the first pass
stands. A test rates a region over `min_tracks` judged tracks at least, depth order and contact
over `depth_coverage` of its tracks too: they judge only where static points lie behind it or
it meets the ground, and a rate over a sliver describes the sliver. `decided_by` names the deciding test, `why` its numbers. Depth order is decided in
rounds: the points of a region found dynamic, or of a smaller region most of another's
violations are blamed on (counts["depth_blame"]) and that depth order itself has not cleared
(reprojection and cheirality cannot see motion along the epipolar lines), are no static
surface for the next round.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...sfm.config import SfmConfig
from ..twoview.classify import ratio_upper
from . import contact as contact_cue
from .tracks import Tracks
from .triangulate import triangulate

GEOMETRIC = ("depth_order", "contact")  # tests a static region can never fail: verify_depth_frac


@dataclass
class VerifyReport:
    """rows: per region; noise: the reference statistics; counts: totals. Per judged track
    (for the fine candidates): xy [N,L,2], valid [N,L], fails [N] (any test failed). tracks:
    every chained track, as refine.verify_masks chained them (the rigidity fit's input)."""

    rows: list[dict]
    noise: dict
    counts: dict = field(default_factory=dict)
    xy: np.ndarray | None = None
    frame: np.ndarray | None = None
    valid: np.ndarray | None = None
    fails: np.ndarray | None = None
    tracks: Tracks | None = None

    def verdicts(self) -> dict[int, str]:
        return {r["id"]: r["verdict"] for r in self.rows}


def _robust_threshold(x: np.ndarray, k: float) -> tuple[float, float, float]:
    med = float(np.median(x))
    mad = float(np.median(np.abs(x - med))) * 1.4826
    return med, mad, med + k * mad


def _project_points(points: np.ndarray, T: np.ndarray, camera, size):
    """(u, v, inverse depth, which) of the points in front of camera T inside the frame,
    projected with the camera model (its distortion included, like the tracks' pixels)."""
    W, H = size
    Xc = points @ T[:3, :3].T + T[:3, 3]
    z = Xc[:, 2]
    ok = z > 1e-9
    uv = np.full((len(z), 2), -1.0)
    if ok.any():
        uv[ok] = np.asarray(camera.img_from_cam(Xc[ok]), np.float64)
    u, v = uv[:, 0], uv[:, 1]
    ok &= np.isfinite(u) & np.isfinite(v) & (u >= 0) & (v >= 0) & (u < W) & (v < H)
    return u[ok], v[ok], 1.0 / z[ok], ok


def static_inverse_depth(u, v, rho, land, tag, qx, qy, qregion, cell: float, size,
                         min_points: int = 2, blame: bool = False):
    """The inverse depth of the static surface a region hides at query pixels (qx, qy) of
    region `qregion`: SfM points that project onto that region in this frame (`land`, the
    instance under each point's pixel) but were observed elsewhere (`tag` != the region:
    not the region's own points), within the 3 x 3 cells of `cell` px around the query: the
    median over those cells of each cell's median rho. A static region hides such
    points behind itself; a region whose static interpretation lies behind them is moving.
    NaN where fewer than `min_points` such points are near. With `blame`, also the region
    (`tag`) most of those points were observed in, per query (-1 where none): the other
    party of a violation, which may be the one that moves."""
    W, H = size
    gw = int(W // cell) + 1
    hidden = land != tag
    u, v, rho, land = u[hidden], v[hidden], rho[hidden], land[hidden].astype(np.int64)
    tag = np.asarray(tag)[hidden].astype(np.int64)
    if len(u) == 0 or len(qx) == 0:
        nan = np.full(len(qx), np.nan)
        return (nan, np.full(len(qx), -1, np.int64)) if blame else nan
    n_reg = int(max(land.max(), int(np.max(qregion)))) + 1
    key = ((v // cell).astype(np.int64) * gw + (u // cell).astype(np.int64)) * n_reg + land
    order = np.lexsort((rho, key))
    key, rho, tag = key[order], rho[order], tag[order]
    head = np.r_[True, key[1:] != key[:-1]]
    starts = np.flatnonzero(head)
    ucount = np.diff(np.r_[starts, len(key)])
    ukey = key[head]
    umed = rho[starts + ucount // 2]  # the median rho per (cell, region) (rho is sorted)
    utag = tag[starts + ucount // 2]  # ... and the region that median point was observed in
    qx_c = (qx // cell).astype(np.int64)
    qy_c = (qy // cell).astype(np.int64)
    vals = np.full((len(qx), 9), np.nan)
    tags = np.full((len(qx), 9), -1, np.int64)
    count = np.zeros(len(qx), np.int64)
    for n, (dy, dx) in enumerate((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)):
        x_, y_ = qx_c + dx, qy_c + dy
        qk = (y_ * gw + x_) * n_reg + np.asarray(qregion, np.int64)
        i = np.clip(np.searchsorted(ukey, qk), 0, len(ukey) - 1)
        hit = (ukey[i] == qk) & (x_ >= 0) & (y_ >= 0)
        vals[hit, n] = umed[i[hit]]
        tags[hit, n] = utag[i[hit]]
        count += np.where(hit, ucount[i], 0)
    with np.errstate(all="ignore"):
        low = np.nanmedian(np.where(count[:, None] > 0, vals, 0.0), axis=1)
    out = np.where(count >= min_points, low, np.nan)
    if not blame:
        return out
    # the region of the cell whose median is nearest the median over the cells
    near = np.argmin(np.where(np.isfinite(vals), np.abs(vals - out[:, None]), np.inf), axis=1)
    who = tags[np.arange(len(qx)), near]
    return out, np.where(np.isfinite(out), who, -1)


def occluder_visibility(tested: np.ndarray, behind: np.ndarray, blamed: np.ndarray,
                        region: np.ndarray, region_ids: np.ndarray, region_tracks: np.ndarray,
                        region_first_dyn: np.ndarray) -> tuple[dict[int, int], dict[int, int]]:
    """Depth order seen from the occluder's side: ({B: judged}, {B: failing}) counts of
    tracks. A track of region A judged against the SfM points of region B (`blamed`, per
    observation) counts for B when A is larger than B and not dynamic in the first pass;
    it fails when most of those observations lie behind B's points.

    Why: a static B's points are seen wherever they project in front of the surface there,
    so a larger region the first pass calls static lies behind them only where a mover
    crosses in front of B. A mover whose static reading is nearer than its true place (it
    moves against the camera, along the epipolar lines) is never behind anything and passes
    every test of its own tracks; but its points, left where it was seen, lie in front of
    whatever it uncovers, frame after frame, and the larger regions there fail depth order
    (on the 600-frame synth courtyard two such cubes made the back wall dynamic). Such a B
    fails this test with most of its judged tracks; the next round decides the others
    without its points. region_ids (sorted), region_tracks and region_first_dyn: each
    region's track count and first-pass dynamic share (a blamed region without tracks of
    its own counts 0 tracks)."""
    n_i, l_i = np.nonzero(tested & (blamed > 0))
    a, b = region[n_i], blamed[n_i, l_i]

    def at(ids: np.ndarray, values: np.ndarray) -> np.ndarray:
        k = np.clip(np.searchsorted(region_ids, ids), 0, len(region_ids) - 1)
        return np.where(region_ids[k] == ids, values[k], 0)

    use = (at(a, region_tracks) > at(b, region_tracks)) & (at(a, region_first_dyn) < 0.5)
    n_i, b, bh = n_i[use], b[use], behind[n_i[use], l_i[use]]
    if len(n_i) == 0:
        return {}, {}
    # one vote per (track, occluder): the majority of that track's observations against B
    span = int(b.max()) + 1
    uk, inv = np.unique(n_i.astype(np.int64) * span + b, return_inverse=True)
    fail = np.bincount(inv, weights=bh.astype(np.float64)) * 2 > np.bincount(inv)
    occ = uk % span
    ids, judged = np.unique(occ, return_counts=True)
    failing = np.bincount(np.searchsorted(ids, occ[fail]), minlength=len(ids))
    return ({int(i): int(j) for i, j in zip(ids, judged)},
            {int(i): int(f) for i, f in zip(ids, failing)})


def interior(id_map: np.ndarray, r: int) -> np.ndarray:
    """The id map with 0 wherever another id is within `r` pixels (region boundaries, where
    stage 01's masks and the SfM points' pixels are least certain)."""
    import cv2

    idm = np.asarray(id_map).astype(np.float32)
    if r <= 0:
        return np.asarray(id_map).astype(np.int64)
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * r + 1, 2 * r + 1))
    same = cv2.erode(idm, k) == cv2.dilate(idm, k)
    return np.where(same, np.asarray(id_map), 0).astype(np.int64)


def _region_at(id_map, u, v, scale_xy) -> np.ndarray:
    idm = np.asarray(id_map)
    h, w = idm.shape
    c = np.clip(np.floor(u * scale_xy[0]).astype(int), 0, w - 1)
    r = np.clip(np.floor(v * scale_xy[1]).astype(int), 0, h - 1)
    return idm[r, c].astype(np.int64)


def verify_regions(tracks: Tracks, poses: dict[int, np.ndarray], camera, points: np.ndarray,
                   point_region: np.ndarray, first_dynamic: np.ndarray, size: tuple[int, int],
                   cfg: SfmConfig, id_maps, info: np.ndarray | None = None) -> VerifyReport:
    """tracks: chained tracks (tracks.py); poses: frame -> world_to_camera [4,4] of the
    registered frames; camera: the pycolmap Camera of the model (undistorts pixels);
    points [M,3] static SfM points and point_region [M] the instance most of each point's
    observations fall on (0: none); first_dynamic [N] bool: the track starts inside stage
    03's mask (such tracks are not noise references); size (W, H); id_maps: stage 01's
    instance ids per frame (which region hides which static point); info [N,L,2,2]: each
    observation's aperture weight (aperture.py), None for isotropic residuals."""
    p = cfg
    W, H = size
    # observations in unregistered frames are dropped; a track needs >= 3 left
    reg = np.zeros(int(max(max(poses, default=0), tracks.frame.max(initial=0))) + 1, bool)
    reg[list(poses)] = True
    valid = (tracks.frame >= 0) & reg[np.maximum(tracks.frame, 0)]
    keep = (valid.sum(1) >= 3) & (tracks.region > 0)
    counts = {"tracks_chained": int(len(tracks)), "tracks_used": int(keep.sum()),
              "mean_length": float(valid[keep].sum(1).mean()) if keep.any() else 0.0}
    if not keep.any():
        return VerifyReport([], {"why": "no track of >= 3 registered frames"}, counts)
    xy, fr, valid = tracks.xy[keep], tracks.frame[keep], valid[keep]
    region, first_dyn = tracks.region[keep], first_dynamic[keep]
    N, L = valid.shape
    rays = np.zeros((N, L, 2))
    rays[valid] = np.asarray(camera.cam_from_img(xy[valid].reshape(-1, 2)), np.float64)
    Ts = np.stack([poses.get(int(f), np.eye(4)) for f in range(len(reg))])
    T = Ts[np.maximum(fr, 0)]
    R, t = T[..., :3, :3], T[..., :3, 3]
    focal = float(np.mean(np.asarray(camera.calibration_matrix())[[0, 1], [0, 1]]))
    fit = triangulate(rays, valid, R, t, focal, info=None if info is None else info[keep])
    n_obs = valid.sum(1)

    # --- the matcher's noise on this clip: reference tracks outside stage 03's masks
    ref = ~first_dyn & np.isfinite(fit.rms_px)
    if ref.sum() < 50:  # too little background outside the masks: every track is a reference
        ref = np.isfinite(fit.rms_px)
    k = p.verify_noise_k
    med, mad, thr_all = _robust_threshold(fit.rms_px[ref], k)
    thr = np.full(N, thr_all)
    per_len = {}
    # the matcher's error grows with the image motion (a near rock moving 5 px per frame is
    # matched less precisely than the far wall): thresholds per track length and per
    # quantile bin of the track's mean image step, each from its own reference tracks
    step = np.nanmean(np.linalg.norm(np.diff(np.where(valid[..., None], xy, np.nan), axis=1),
                                     axis=-1), axis=1)
    step = np.where(np.isfinite(step), step, 0.0)
    # ... a parallax effect: a camera that only turns moves every static pixel alike, and
    # there the bins would sort the movers into a bin of their own that then calls them noise
    no_baseline = bool(fit.at_infinity.all())
    bins = 1 if no_baseline else p.verify_motion_bins
    for n in np.unique(n_obs):
        sel = ref & (n_obs == n)
        if sel.sum() < 50:
            continue
        m_, d_, t_ = _robust_threshold(fit.rms_px[sel], k)
        thr[n_obs == n] = t_
        row = {"reference_tracks": int(sel.sum()), "median_px": m_, "mad_px": d_,
               "threshold_px": t_, "by_step": []}
        nb = max(1, min(bins, int(sel.sum() // 50)))
        edges = np.quantile(step[sel], np.linspace(0, 1, nb + 1)[1:-1]) if nb > 1 else []
        b_all = np.digitize(step, edges)
        b_ref = b_all[sel]
        for b in range(nb):
            mb, db, tb = _robust_threshold(fit.rms_px[sel][b_ref == b], k)
            thr[(n_obs == n) & (b_all == b)] = tb
            lo = 0.0 if b == 0 else float(edges[b - 1])
            row["by_step"].append({"step_px_from": lo, "median_px": mb, "mad_px": db,
                                   "threshold_px": tb})
        per_len[int(n)] = row
    noise = {"reference_tracks": int(ref.sum()), "median_rms_px": med, "mad_px": mad,
             "threshold_px": thr_all, "k": k, "per_length": per_len, "motion_bins": bins,
             "reference_outlier_rate": float(np.mean(fit.rms_px[ref] > thr[ref]))}
    fails_rep = fit.rms_px > thr

    # --- inverse depth and its uncertainty
    idx = np.arange(N)
    first = np.argmax(valid, axis=1)
    last = L - 1 - np.argmax(valid[:, ::-1], axis=1)
    C = -np.einsum("nlji,nlj->nli", R, t)  # camera centres
    base = C[idx, last] - C[idx, first]
    ray0 = np.einsum("nji,nj->ni", R[idx, first],
                     np.concatenate([rays[idx, first], np.ones((N, 1))], 1))
    ray0 /= np.linalg.norm(ray0, axis=1, keepdims=True)
    b_perp = np.linalg.norm(np.cross(base, ray0), axis=1)  # |B| sin(angle to the ray)
    # the angular noise a static track may have: its reprojection error may reach the
    # threshold, so its depth may be off by that much (per view, two views at the ends)
    sigma_ang = np.sqrt(2.0) * thr / focal
    sigma_rho = sigma_ang / np.maximum(b_perp, 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.where(valid, 1.0 / fit.depth, np.nan)  # depth inf (at infinity) -> 0
    z = p.verify_z
    rho_med = np.nanmedian(np.where(valid, rho, np.nan), axis=1)
    fails_cheir = rho_med < -z * sigma_rho

    # --- contact: where the region meets the ground in the image, its static reading must
    # not float above the ground (contact.py)
    fails_contact, contact_ok, ground = _contact_test(p, fit, rho_med, sigma_rho, points, poses, camera, xy, fr,
                                                      valid, region, id_maps, size)
    counts["ground"] = ground.to_json() if ground is not None else None

    # the depth test and the verdicts in rounds: the SfM points of a region found dynamic
    # (a mover the first pass missed, triangulated by COLMAP at its wrong static depth) are
    # no static surface for the others; drop them and decide again (at most 4 rounds)
    region_ids, region_of, region_tracks = np.unique(region, return_inverse=True, return_counts=True)
    region_first_dyn = np.bincount(region_of, weights=first_dyn.astype(np.float64)) / region_tracks
    excluded: set[int] = set()
    blame_log: list[dict] = []
    visibility_log: list[dict] = []
    all_points, all_regions = points, point_region
    for _round in range(4):
        keep_pts = ~np.isin(all_regions, np.fromiter(excluded, np.int64))
        points, point_region = all_points[keep_pts], all_regions[keep_pts]
        # --- depth order against the static points, per observation; a region's own SfM
        # points (a mover COLMAP kept, triangulated at its wrong static depth) are left out
        cell = max(2.0, p.verify_cell_frac * max(W, H))
        h, w = np.asarray(id_maps[0]).shape
        scale_xy = (w / W, h / H)
        r_in = int(round(p.verify_interior_frac * max(h, w)))
        behind = np.zeros((N, L), bool)
        tested = np.zeros((N, L), bool)
        blamed = np.full((N, L), -1, np.int64)  # the region of the points a track lies behind
        if len(points):
            for f, Tf in poses.items():
                sel = valid & (fr == f)
                if not sel.any():
                    continue
                u, v, rs, ok = _project_points(points, Tf, camera, size)
                inner = interior(id_maps[f], r_in)
                land = _region_at(inner, u, v, scale_xy)
                n_i, l_i = np.nonzero(sel)
                # only observations and points inside the region's interior take part
                deep = _region_at(inner, xy[n_i, l_i, 0], xy[n_i, l_i, 1], scale_xy) == region[n_i]
                n_i, l_i = n_i[deep], l_i[deep]
                r_s, who = static_inverse_depth(u, v, rs, land, point_region[ok], xy[n_i, l_i, 0],
                                                xy[n_i, l_i, 1], region[n_i], cell, size, blame=True)
                t_ok = np.isfinite(r_s)
                a_, b_ = n_i[t_ok], l_i[t_ok]
                tested[a_, b_] = True
                behind[a_, b_] = rho[a_, b_] < r_s[t_ok] - z * sigma_rho[a_]
                blamed[a_, b_] = who[t_ok]
        n_tested = tested.sum(1)
        # a track is behind the static scene when most of its tested observations are
        depth_ok = n_tested > 0
        fails_depth = depth_ok & (behind.sum(1) * 2 > n_tested)
        vis_judged, vis_fails = occluder_visibility(tested, behind, blamed, region, region_ids,
                                                    region_tracks, region_first_dyn)

        # cheirality can only be judged with a baseline: sigma_rho finite and small enough
        cheir_ok = np.isfinite(sigma_rho) & (b_perp > 0)
        fails = fails_rep | fails_cheir | fails_depth | fails_contact
        rows = []
        vis_suspects: list[dict] = []
        min_tracks = p.verify_min_tracks
        dyn_frac, sta_frac = p.verify_dynamic_frac, p.verify_static_frac
        depth_frac = p.verify_depth_frac
        coverage = p.verify_depth_coverage
        wz = p.verify_wilson_z
        for k_id in np.unique(region):
            s = region == k_id
            n = int(s.sum())
            # each test's failure rate among the tracks it can judge (the depth test needs a
            # static point near the track); a test that judged too few tracks has no rate
            tests, bounds = {}, {}
            for name, fail, can in (("reprojection", fails_rep, np.ones(N, bool)),
                                    ("cheirality", fails_cheir, cheir_ok),
                                    ("depth_order", fails_depth, depth_ok),
                                    ("contact", fails_contact, contact_ok),
                                    ("visibility", None, None)):
                if fail is None:  # counted per occluder (occluder_visibility), not per own track
                    m, nf = int(vis_judged.get(int(k_id), 0)), int(vis_fails.get(int(k_id), 0))
                else:
                    m = int((s & can).sum())
                    nf = int(fail[s & can].sum())
                enough = max(min_tracks, coverage * n) if name in GEOMETRIC else min_tracks
                tests[name] = (nf / m if m >= enough else None, m)
                # Wilson bounds at wilson_z sigmas: a verdict must hold beyond the chance of a
                # few tracks (a small region's 15 of 49 is not "a quarter")
                bounds[name] = (1.0 - ratio_upper(m - nf, m, wz), ratio_upper(nf, m, wz))
            rated = {k: v[0] for k, v in tests.items() if v[0] is not None}
            by = max(rated, key=rated.get) if rated else "none"
            worst = rated.get(by, 0.0)
            # visibility is one contradiction seen from the other party: it keeps a region
            # from "static" and drops its points from the static surface (below), but cannot
            # say alone which of the two moves (on the long courtyard the floor failed it on
            # 28 tracks of the back wall, the one larger region, at their shared edge)
            low = {k: bounds[k][0] for k in rated if k != "visibility"}
            high = max((bounds[k][1] for k in rated), default=1.0)
            if "visibility" in rated and bounds["visibility"][0] >= dyn_frac and int(k_id) not in excluded:
                vis_suspects.append({"round": _round + 1, "region": int(k_id),
                                     "judged": tests["visibility"][1],
                                     "fail_visibility": round(rated["visibility"], 3)})
            row = {"id": int(k_id), "tracks": n, "fail_frac": float(fails[s].mean()),
                   **{f"fail_{k}": v[0] for k, v in tests.items()},
                   **{f"judged_{k}": v[1] for k, v in tests.items()},
                   "median_rms_px": float(np.median(fit.rms_px[s])),
                   "median_angle_deg": float(np.degrees(np.median(fit.angle[s]))),
                   "first_pass_dynamic_frac": float(first_dyn[s].mean())}
            if n < min_tracks:
                row.update(verdict="undecided", decided_by="none",
                           why=f"{n} tracks (< {min_tracks})")
            elif any(low[k] >= (depth_frac if k in GEOMETRIC else dyn_frac) for k in low):
                by = max(low, key=lambda k: low[k] - (depth_frac if k in GEOMETRIC else dyn_frac))
                need = depth_frac if by in GEOMETRIC else dyn_frac
                row.update(verdict="dynamic", decided_by=by,
                           why=f"{by}: {100 * rated[by]:.0f}% of {tests[by][1]} tracks fail (lower "
                               f"bound {100 * low[by]:.0f}% >= {100 * need:.0f}%)")
            elif high <= sta_frac:
                row.update(verdict="static", decided_by="all",
                           why=f"every test passes: at most {100 * worst:.0f}% of the tracks fail "
                               f"({', '.join(f'{k} {tests[k][1]}' for k in rated)} judged)")
            else:
                row.update(verdict="undecided", decided_by="none",
                           why=f"{by}: {100 * worst:.0f}% of the tracks fail, between the static "
                               "and dynamic fractions: the first pass stands")
            rows.append(row)
        # Depth order has two parties: the region that lies behind and the points it hides.
        # When most of a region's violations are the points of one smaller region that no
        # test has cleared (not verified static with depth order among its tests: too few
        # tracks, undecided, or passed by reprojection alone), that one is as likely the
        # mover (a mover COLMAP triangulated in front of its true place lands, in the other
        # frames, in front of the ground it passes over): its points are no
        # static surface for the next round, which decides again without them. A mover that
        # sinks behind a wall verified static (depth order among its tests) keeps its verdict.
        n_tracks = {r["id"]: r["tracks"] for r in rows}
        # cleared: verified static with depth order among the tests that judged it. Reprojection
        # and cheirality cannot see motion along the epipolar lines (motion-notes.md), so a
        # region they alone pass may still be the mover: on the 600-frame synth courtyard a
        # cube sliding with the slow camera passed both, and the points COLMAP gave it made
        # the floor and the back wall "lie behind" them (81% and 47% of their violations).
        cleared = {r["id"] for r in rows if r["verdict"] == "static"
                   and r["fail_depth_order"] is not None}
        suspects = set()
        for r in rows:
            if r["decided_by"] != "depth_order":
                continue
            s = (region == r["id"]) & fails_depth
            who = blamed[s][behind[s] & (blamed[s] >= 0)]
            if len(who) == 0:
                continue
            ids, cnt = np.unique(who, return_counts=True)
            q, share = int(ids[np.argmax(cnt)]), float(cnt.max() / len(who))
            r["depth_blame"] = {"region": q, "share": round(share, 3)}
            # region 0 is no region (pixels outside every instance): never a suspect
            if (q > 0 and share >= 0.5 and n_tracks.get(q, 0) < r["tracks"] and q not in cleared
                    and q not in excluded):
                suspects.add(q)
                blame_log.append({"round": _round + 1, "region": r["id"], "behind_points_of": q,
                                  "share": round(share, 3), "fail_depth_order": r["fail_depth_order"]})
                r.update(verdict="undecided", decided_by="none",
                         why=r["why"] + f"; {100 * share:.0f}% of it behind the points of region {q} "
                             f"({n_tracks.get(q, 0)} tracks, smaller, not cleared by depth order): decided again "
                             "without them")
        # a region most of whose judged visibility tracks lie behind its points left them
        # where a static surface would be seen (occluder_visibility): no static surface either
        suspects |= {v["region"] for v in vis_suspects}
        visibility_log += vis_suspects
        dyn_now = {r["id"] for r in rows if r["verdict"] == "dynamic"}
        if dyn_now | suspects <= excluded:
            break
        excluded |= dyn_now | suspects
    counts["depth_rounds"] = _round + 1
    counts["depth_blame"] = blame_log
    counts["visibility_suspects"] = visibility_log
    counts.update({v: sum(r["verdict"] == v for r in rows)
                   for v in ("dynamic", "static", "undecided")})
    counts["tracks_failing"] = {"reprojection": int(fails_rep.sum()),
                                "cheirality": int(fails_cheir.sum()),
                                "depth_order": int(fails_depth.sum()),
                                "contact": int(fails_contact.sum()),
                                "visibility": int(sum(vis_fails.values()))}
    return VerifyReport(rows, noise, counts, xy, fr, valid, fails)


def _by_frame(mask: np.ndarray, frame: np.ndarray) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """frame -> (track, observation) indices of the True entries of `mask` [N,L] in it."""
    n_i, l_i = np.nonzero(mask)
    f = frame[n_i, l_i]
    order = np.argsort(f, kind="stable")
    n_i, l_i, f = n_i[order], l_i[order], f[order]
    keys, starts = np.unique(f, return_index=True)
    ends = np.r_[starts[1:], len(f)]
    return {int(k): (n_i[a:b], l_i[a:b]) for k, a, b in zip(keys, starts, ends)}


def _contact_test(p, fit, rho_med, sigma_rho, points, poses, camera, xy, fr, valid, region, id_maps, size):
    """(fails [N], judged [N], the ground plane or None): a track is judged where one of its
    observations lies within verify_contact_reach_frac above its region's contact band
    (contact.contact_below) and the ground under that contact is ground in 3D
    (contact.flat_ground_map); the observation's static reading is carried down its image
    column to the contact at its depth in that camera. The track fails when the median of
    those carried readings is above the ground by more than verify_contact_float x the
    camera height, even at verify_z sigmas farther."""
    N = len(region)
    fails, judged = np.zeros(N, bool), np.zeros(N, bool)
    if not p.verify_contact or len(points) < 50 or len(poses) < 2:
        return fails, judged, None
    ground = contact_cue.ground_under_cameras(points, poses, seed=p.seed)
    if ground is None:
        return fails, judged, None
    W, H = size
    h, w = np.asarray(id_maps[0]).shape
    sx, sy = w / W, h / H
    # ground regions: instances whose own tracks triangulate onto the plane (a mover's
    # tracks read at a wrong depth are off it; SfM points of the ground hidden behind a car
    # would land on the car, so they cannot say which instance is ground)
    X = fit.X
    finite = np.isfinite(X).all(1) & (rho_med > 0)
    on_plane = finite & (np.abs(ground.height(np.where(finite[:, None], X, 0.0))) < ground.threshold)
    gids = np.fromiter(contact_cue.ground_regions(np.where(finite, region, 0), on_plane), np.int64)
    if not len(gids):
        return fails, judged, ground
    gap = max(1, int(round(p.verify_contact_band_frac * max(h, w))))
    reach = max(0, int(round(p.verify_contact_reach_frac * max(h, w))))
    # the static reading, moved along its ray within verify_z sigmas of inverse depth: the
    # point may be as far as 1 / (rho - z sigma) (at infinity when that is <= 0), a depth
    # `stretch` times the reading's. It floats when even the farthest reading is above the
    # allowed height.
    z = p.verify_z
    ok = finite & np.isfinite(sigma_rho)
    rho_far = rho_med - z * sigma_rho
    with np.errstate(divide="ignore", invalid="ignore"):
        stretch = np.where(rho_far > 0, rho_med / rho_far, np.inf)
    Xs = np.where(ok[:, None], X, 0.0)
    is_ground = np.isin(region, gids)
    carried = np.full(valid.shape, np.nan)   # per observation: the far reading's height at its contact
    # the observations grouped by frame once (a stable sort), not one scan of all per frame
    tested = _by_frame(valid & ok[:, None], fr)
    ground_obs = _by_frame(valid & (is_ground & finite)[:, None], fr)
    for f in poses:
        if f >= len(id_maps) or f not in tested:
            continue
        idm = np.asarray(id_maps[f])
        below = contact_cue.contact_below(idm, contact_cue.contact_band(idm, gids, gap))
        # the ground under a contact must be ground in 3D too: at least half of the ground
        # regions' tracks seen near that pixel (2 or more) lie on the plane (an instance
        # boundary that gives a wall's foot to the floor's instance puts the contact on the wall)
        g_i, g_l = ground_obs.get(f, (np.zeros(0, np.int64),) * 2)
        flat = contact_cue.flat_ground_map(xy[g_i, g_l] * [sx, sy], on_plane[g_i], (h, w), gap)
        n_i, l_i = tested[f]
        c = np.clip(np.floor(xy[n_i, l_i, 0] * sx).astype(int), 0, w - 1)
        r = np.clip(np.floor(xy[n_i, l_i, 1] * sy).astype(int), 0, h - 1)
        rb = below[r, c]
        # an observation of the region within `reach` rows above where it meets the ground
        hit = (rb >= 0) & (rb - r <= reach) & (idm[r, c] == region[n_i])
        hit[hit] = flat[np.minimum(rb[hit] + gap, h - 1), c[hit]]
        if not hit.any():
            continue
        n_i, l_i, c, rb = n_i[hit], l_i[hit], c[hit], rb[hit]
        # the reading carried to the contact pixel at the reading's depth in this camera:
        # exact for a face square to the view; for one that recedes downwards (the top of a
        # box, the ground) the contact is nearer than that, so the carried reading lies
        # lower: it can only understate how far a region floats
        Rf, tf = poses[f][:3, :3], poses[f][:3, 3]
        depth = Xs[n_i] @ Rf[2] + tf[2]
        uv = np.stack([(c + 0.5) / sx, (rb + 0.5) / sy], 1)
        ray = np.concatenate([np.asarray(camera.cam_from_img(uv), np.float64), np.ones((len(uv), 1))], 1)
        dn = (ray @ Rf) @ ground.normal          # height change per unit depth along the ray
        centre = -Rf.T @ tf
        # only rays that point down to the ground can be judged (a ray above the horizon
        # meets no flat ground, whatever the depth); a reading that may lie at infinity
        # meets the ground somewhere along that ray: -inf
        down = (dn < 0) & (depth > 0)
        with np.errstate(invalid="ignore"):
            height = ground.height(centre) + depth * stretch[n_i] * dn
        carried[n_i[down], l_i[down]] = np.where(np.isfinite(stretch[n_i]), height, -np.inf)[down]
    seen = ~np.isnan(carried)
    any_seen = seen.any(1)
    judged = any_seen & ~is_ground
    # a track's contact height: the median over its observations that meet the ground
    lowest = np.full(N, -np.inf)
    lowest[any_seen] = np.nanmedian(carried[any_seen], axis=1)
    fails = judged & (lowest > p.verify_contact_float * ground.camera_height)
    return fails, judged, ground
