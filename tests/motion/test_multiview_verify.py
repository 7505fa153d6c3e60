"""The multi-view motion test of stage 04 (tracks, triangulation, per-region verdicts) against
exact geometry: cameras and points made here, the answers known in closed form."""
from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from dshgs.motion.multiview.tracks import Tracks, chain_tracks
from dshgs.motion.multiview.triangulate import triangulate
from dshgs.motion.multiview.verify import verify_regions
from dshgs.params import configure
from dshgs.sfm.config import SfmConfig

W, H, F = 320, 240, 300.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])


def _camera() -> pycolmap.Camera:
    return pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[F, F, W / 2, H / 2])


def _w2c(eye: np.ndarray, yaw: float = 0.0) -> np.ndarray:
    """Camera at `eye` looking along +z (world = OpenCV axes), turned by `yaw` about y."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def _project(T: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Xc = X @ T[:3, :3].T + T[:3, 3]
    return Xc[:, :2] / Xc[:, 2:3] * F + K[:2, 2], Xc[:, 2]


def _poses(n: int, step=(0.2, 0.0, 0.0), yaw_step: float = 0.01) -> dict[int, np.ndarray]:
    return {t: _w2c(np.asarray(step) * t, yaw_step * t) for t in range(n)}


def test_triangulate_exact_static_point_and_behind_and_moving():
    poses = _poses(5)
    rng = np.random.default_rng(0)
    X = rng.uniform([-2, -1, 4], [2, 1, 9], size=(50, 3))
    obs = np.stack([_project(poses[t], X)[0] for t in range(5)], axis=1)  # [N,5,2]
    rays = (obs - K[:2, 2]) / F
    Ts = np.stack([poses[t] for t in range(5)])[None].repeat(len(X), 0)
    valid = np.ones((len(X), 5), bool)
    fit = triangulate(rays, valid, Ts[..., :3, :3], Ts[..., :3, 3], F)
    np.testing.assert_allclose(fit.X, X, rtol=1e-9, atol=1e-9)
    assert np.nanmax(fit.residual_px) < 1e-7
    z_ref = np.stack([_project(poses[t], X)[1] for t in range(5)], axis=1)
    np.testing.assert_allclose(fit.depth, z_ref, rtol=1e-9)
    # a point behind the cameras: its rays diverge; DLT + Gauss-Newton put it at negative depth
    Xb = np.array([[0.3, 0.1, -6.0]])
    ob = np.stack([_project(poses[t], Xb)[0] for t in range(5)], axis=1)
    fb = triangulate((ob - K[:2, 2]) / F, valid[:1], Ts[:1, :, :3, :3], Ts[:1, :, :3, 3], F)
    assert (fb.depth < 0).all() and fb.rms_px[0] < 1e-6
    # a point moving across the view (not along the epipolar lines): pixels of residual
    Xm = np.stack([X[0] + np.array([0.0, 0.15 * t, 0.0]) for t in range(5)])
    om = np.stack([_project(poses[t], Xm[t:t + 1])[0][0] for t in range(5)])[None]
    fm = triangulate((om - K[:2, 2]) / F, valid[:1], Ts[:1, :, :3, :3], Ts[:1, :, :3, 3], F)
    assert fm.rms_px[0] > 2.0


def test_chain_tracks_follows_a_known_flow_and_stops_at_instances():
    """Frames t -> t+1 shift every pixel by (3, 1) px; the left half of each frame is
    instance 1, the right half instance 2. A track goes on exactly along the flow and ends
    when it would cross into the other instance."""
    T = 5
    ids = np.zeros((H, W), np.uint32)
    ids[:, : W // 2], ids[:, W // 2:] = 1, 2
    id_maps = [ids] * T
    rng = np.random.default_rng(1)
    pairs = []
    for t in range(T - 1):
        a = rng.uniform([0, 0], [W, H], size=(6000, 2))
        pairs.append({"i": t, "j": t + 1, "ptsA": a, "ptsB": a + [3.0, 1.0],
                      "certainty": np.ones(len(a))})
    tr = chain_tracks(pairs, id_maps, (W, H), max_len=5, per_start=500, radius_px=4.0)
    full = tr.length == 5
    # the 500 tracks from frame 0: a neighbour within 4 px 3 times (p ~ 0.98^3), minus the
    # ones that cross the instance boundary or leave the frame (~ 12 px of 320 and 240)
    assert 300 < full.sum() <= 500
    steps = np.diff(tr.xy[full], axis=1)
    np.testing.assert_allclose(steps, np.broadcast_to([3.0, 1.0], steps.shape), atol=1e-9)
    # no track leaves its instance
    xs = tr.xy[..., 0]
    inst = np.where(np.isnan(xs), 0, np.where(xs < W // 2, 1, 2))
    assert ((inst == tr.region[:, None]) | (inst == 0)).all()


def _tracks_of(trajectories: dict[int, np.ndarray], poses, noise_px, rng) -> Tracks:
    """Tracks of region id -> world points [N,L,3] over frames 0..L-1, with pixel noise."""
    xs, fs, rs = [], [], []
    for rid, P in trajectories.items():
        N, L, _ = P.shape
        xy = np.stack([_project(poses[t], P[:, t])[0] for t in range(L)], axis=1)
        xs.append(xy + rng.normal(0, noise_px, xy.shape))
        fs.append(np.broadcast_to(np.arange(L), (N, L)))
        rs.append(np.full(N, rid))
    return Tracks(np.concatenate(xs), np.concatenate(fs).copy(), np.concatenate(rs))


def _id_maps(tracks: Tracks, L: int, background: int = 1) -> list[np.ndarray]:
    """Per frame: `background` everywhere, each other region painted as the convex hull of
    its tracks' pixels (what stage 01 would segment)."""
    import cv2

    maps = []
    for t in range(L):
        m = np.full((H, W), background, np.uint32)
        for rid in np.unique(tracks.region):
            if rid == background:
                continue
            xy = tracks.xy[tracks.region == rid, t]
            hull = cv2.convexHull(np.round(xy).astype(np.int32))
            cv2.fillConvexPoly(m, hull, int(rid))
        maps.append(m)
    return maps


@pytest.mark.parametrize("noise_px", [0.2, 0.5])
def test_verify_regions_three_kinds_of_region(noise_px):
    """Camera dollies 2 m along x. Region 1: static background wall at z = 12
    (the noise reference); region 2: a box moving exactly along the camera's travel at half
    its speed (every pair epipolar-consistent: k = 2 puts its static interpretation behind
    the wall); region 3: a box moving up (reprojection); region 4: a static near box."""
    L = 5
    poses = _poses(L, step=(0.5, 0, 0), yaw_step=0.0)
    rng = np.random.default_rng(2)

    def static(lo, hi, n):
        P = rng.uniform(lo, hi, size=(n, 3))
        return np.repeat(P[:, None], L, axis=1)

    wall = static([-6, -3, 12], [6, 3, 12.2], 600)
    par0 = rng.uniform([-0.8, -0.5, 7.0], [0.8, 0.5, 7.6], size=(150, 3))
    par = np.stack([par0 + [0.25 * t, 0, 0] for t in range(L)], axis=1)  # half the camera speed
    up0 = rng.uniform([-2.5, -0.5, 6.0], [-1.5, 0.5, 6.5], size=(150, 3))
    up = np.stack([up0 + [0, -0.1 * t, 0] for t in range(L)], axis=1)
    near = static([1.5, 0.2, 3.0], [2.2, 0.8, 3.4], 150)
    # the wall behind the near box is hidden there: no track of it in those frames
    hidden = np.zeros(len(wall), bool)
    for t in range(L):
        box, _ = _project(poses[t], near[:, 0])
        w_xy, _ = _project(poses[t], wall[:, 0])
        hidden |= ((w_xy >= box.min(0) - 2) & (w_xy <= box.max(0) + 2)).all(1)
    wall = wall[~hidden]
    tracks = _tracks_of({1: wall, 2: par, 3: up, 4: near}, poses, noise_px, rng)
    points = np.concatenate([wall[:, 0], near[:, 0]])
    tags = np.r_[np.ones(len(wall), np.int64), np.full(len(near), 4)]
    first_dyn = np.isin(tracks.region, [3])  # what a two-view test would have found
    rep = verify_regions(tracks, poses, _camera(), points, tags, first_dyn, (W, H), SfmConfig(),
                         _id_maps(tracks, L))
    rows = {r["id"]: r for r in rep.rows}
    # the noise comes out as the noise put in (RMS over 5 views, 3 dof: ~ sqrt(7/10) sigma
    # per coordinate, sqrt(2) per point)
    assert 0.5 * noise_px < rep.noise["median_rms_px"] < 1.6 * noise_px
    assert rows[1]["verdict"] == "static" and rows[4]["verdict"] == "static"
    assert rows[2]["verdict"] == "dynamic" and rows[2]["decided_by"] == "depth_order"
    assert rows[2]["fail_reprojection"] < 0.2  # the degenerate mover fits a static point
    assert rows[3]["verdict"] == "dynamic" and rows[3]["decided_by"] == "reprojection"


def test_verify_regions_cheirality_of_a_mover_faster_than_the_camera():
    """A box moving along the camera's travel at twice its speed: k = -1, its static
    interpretation lies behind the cameras."""
    L = 5
    poses = _poses(L, step=(0.5, 0, 0), yaw_step=0.0)
    rng = np.random.default_rng(3)
    wall = np.repeat(rng.uniform([-6, -3, 12], [6, 3, 12.2], size=(400, 3))[:, None], L, 1)
    f0 = rng.uniform([-0.8, -0.5, 6.0], [0.8, 0.5, 6.5], size=(150, 3))
    fast = np.stack([f0 + [1.0 * t, 0, 0] for t in range(L)], axis=1)
    tracks = _tracks_of({1: wall, 2: fast}, poses, 0.2, rng)
    rep = verify_regions(tracks, poses, _camera(), np.zeros((0, 3)), np.zeros(0, np.int64),
                         np.zeros(len(tracks), bool), (W, H), SfmConfig(), _id_maps(tracks, L))
    rows = {r["id"]: r for r in rep.rows}
    assert rows[2]["verdict"] == "dynamic" and rows[2]["decided_by"] == "cheirality"
    assert rows[1]["verdict"] == "static"


def _road_scene(seed: int, car_y: tuple[float, float], box_y: tuple[float, float], full_faces: bool):
    """A camera driving forward (1 m a frame, 1.3 m above the ground; world = OpenCV axes, y
    down, the ground at y = 1.3) over a road (region 1) towards a far wall (3); a car's front
    (2) comes towards it at 1.5 x its speed: k = 1 / 2.5, its static reading at 0.4 x the
    depth fits every view and lies in front of the road (depth order passes), while its lower
    edge, on the road in the image, floats 0.6 x 1.3 = 0.78 m above it, over
    verify_contact_float (0.5 x 1.3 m); a static box (4) stands on the road. The car's and
    box's tracks span y over `car_y` / `box_y` (top, bottom); with `full_faces` the id maps
    still cover both faces down to the road (stage 01 segments the whole object).
    Returns (tracks, poses, points, point tags, id maps); the road behind the car and the box
    is hidden: no track of it there."""
    L = 5
    poses = _poses(L, step=(0.0, 0.0, 1.0), yaw_step=0.0)
    rng = np.random.default_rng(seed)

    def static(lo, hi, n):
        return np.repeat(rng.uniform(lo, hi, size=(n, 3))[:, None], L, axis=1)

    road = static([-4, 1.3, 7], [4, 1.3, 30], 900)
    wall = static([-6, -3, 40], [6, 1.2, 40.2], 300)
    box = static([1.5, box_y[0], 10.0], [2.5, box_y[1], 10.2], 150)
    car0 = rng.uniform([-1.2, car_y[0], 14.0], [-0.2, car_y[1], 14.1], size=(200, 3))
    car = np.stack([car0 + [0, 0, -1.5 * t] for t in range(L)], axis=1)
    tracks = _tracks_of({1: road, 2: car, 3: wall, 4: box}, poses, 0.2, rng)
    if full_faces:
        faces = {2: np.stack([np.array([[-1.2, car_y[0], 14.0], [-0.2, car_y[0], 14.0], [-1.2, 1.3, 14.0],
                                        [-0.2, 1.3, 14.0]]) + [0, 0, -1.5 * t] for t in range(L)], axis=1),
                 4: np.repeat(np.array([[1.5, box_y[0], 10.0], [2.5, box_y[0], 10.0], [1.5, 1.3, 10.0],
                                        [2.5, 1.3, 10.0]])[:, None],
                              L, axis=1)}
        corners = [np.stack([_project(poses[t], P[:, t])[0] for t in range(L)], 1) for P in faces.values()]
        maps = _id_maps(Tracks(np.concatenate([tracks.xy] + corners), np.zeros((len(tracks) + 8, L), np.int64),
                               np.r_[tracks.region, np.full(4, 2), np.full(4, 4)]), L)
    else:
        maps = _id_maps(tracks, L)
    seen = np.ones(len(tracks), bool)
    for t in range(L):
        x = np.clip(np.round(tracks.xy[:, t]).astype(int), 0, [W - 1, H - 1])
        seen &= (tracks.region != 1) | (maps[t][x[:, 1], x[:, 0]] == 1)
    tracks = Tracks(tracks.xy[seen], tracks.frame[seen], tracks.region[seen])
    points = np.concatenate([road[:, 0], wall[:, 0], box[:, 0]])
    tags = np.r_[np.ones(len(road), np.int64), np.full(len(wall), 3), np.full(len(box), 4)]
    return tracks, poses, points, tags, maps


def _contact_rows(scene, params: dict) -> tuple[dict, dict]:
    tracks, poses, points, tags, maps = scene
    rep = verify_regions(tracks, poses, _camera(), points, tags, np.zeros(len(tracks), bool), (W, H), configure(SfmConfig, **params),
                         maps)
    return {r["id"]: r for r in rep.rows}, rep.counts


def test_verify_regions_contact_finds_oncoming_traffic():
    """_road_scene with the car's and box's tracks over their whole faces."""
    scene = _road_scene(4, car_y=(0.3, 1.3), box_y=(0.5, 1.3), full_faces=False)
    rows, counts = _contact_rows(scene, {})
    g = counts["ground"]
    np.testing.assert_allclose(g["normal"], [0, -1, 0], atol=1e-2)
    assert abs(g["camera_height"] - 1.3) < 0.01
    assert rows[2]["fail_reprojection"] < 0.2 and not rows[2]["fail_depth_order"]  # blind to both
    assert rows[2]["verdict"] == "dynamic" and rows[2]["decided_by"] == "contact", rows[2]
    # nearly every box track is judged now (each is carried down to where the box meets the road);
    # measured 1 of 150 fails: a track seen along the direction of travel, its depth loose
    assert rows[4]["judged_contact"] >= 0.9 * rows[4]["tracks"] and rows[4]["fail_contact"] <= 0.02, rows[4]
    assert rows[4]["verdict"] == "static" and rows[1]["verdict"] == "static"
    # without the contact test the car passes
    off, _ = _contact_rows(scene, {"verify_contact": False})
    assert off[2]["verdict"] != "dynamic"


def test_contact_reading_is_carried_down_to_where_a_region_meets_the_ground():
    """The same car seen only by tracks on its upper half (a dark, plain lower body gives the
    matcher nothing) and stage 01 segmenting its whole face: no track lies in the band along
    its lower edge, so a test of the band alone cannot judge it. Each observation carried
    down its image column to the contact, at its own depth, reads the car's lower edge, 0.78
    m over the road. The box, also tracked on its upper part only, reads its contact on the
    ground."""
    scene = _road_scene(5, car_y=(0.3, 0.8), box_y=(0.3, 0.8), full_faces=True)
    band_only, _ = _contact_rows(scene, {"verify_contact_reach_frac": 0.0})
    assert band_only[2]["fail_contact"] is None and band_only[2]["verdict"] != "dynamic", band_only[2]
    carried, _ = _contact_rows(scene, {})
    assert carried[2]["verdict"] == "dynamic" and carried[2]["decided_by"] == "contact", carried[2]
    assert carried[2]["fail_contact"] >= 0.9, carried[2]
    assert carried[4]["judged_contact"] >= 100 and carried[4]["fail_contact"] <= 0.02, carried[4]
    assert carried[4]["verdict"] == "static", carried[4]


def test_contact_below_follows_a_region_down_to_its_band():
    from dshgs.motion.multiview.contact import contact_band, contact_below

    idm = np.array([[2, 2, 3],
                    [2, 2, 3],
                    [2, 5, 3],
                    [1, 1, 1]])
    band = contact_band(idm, np.array([1]), 1)
    np.testing.assert_array_equal(band, [[0, 0, 0], [0, 0, 0], [1, 1, 1], [0, 0, 0]])
    below = contact_below(idm, band)
    # column 0: region 2 runs down to its band at row 2; column 1: region 2 stops at row 1
    # (region 5 below it), region 5 is its own band; the ground itself is not in a band
    np.testing.assert_array_equal(below, [[2, -1, 2], [2, -1, 2], [2, 2, 2], [-1, -1, -1]])


def test_flat_ground_map_trusts_a_ground_pixel_only_where_its_tracks_lie_on_the_plane():
    from dshgs.motion.multiview.contact import flat_ground_map

    # cells of 4 px: on the left ground-instance tracks on the plane, on the right the foot of
    # a wall inside the floor's instance (its tracks off the plane), in the middle none
    px = np.array([[1, 1], [2, 6], [5, 2], [30, 2], [29, 5], [26, 6], [31, 1]], np.float64)
    on = np.array([True, True, True, False, False, True, False])
    flat = flat_ground_map(px, on, (8, 32), 4)
    assert flat[0, 0] and flat[7, 3]                  # 3 of 3 on the plane
    assert not flat[0, 31] and not flat[7, 28]        # 1 of 4 on the plane
    assert not flat[4, 16]                            # no track near: no evidence


def test_verify_regions_blames_depth_order_on_the_stale_points_of_a_smaller_region():
    """The other party of a depth-order violation. Region 1: a static wall (z = 12), the
    camera dollies along x. Region 2: a box (z = 6) that moves up 1 m a frame, with too few
    tracks for a verdict of its own, but whose SfM points COLMAP triangulated where it was
    in frame 0 (what happened on the synth parallel scene: the undetected mover's points
    poisoned the floor, which was called dynamic). In frames 1-4 those points land on the
    wall, in front of it: the wall's tracks there lie behind them. The wall is the larger
    region, so the box's points are dropped and the wall decided again without them."""
    L = 5
    poses = _poses(L, step=(0.5, 0, 0), yaw_step=0.0)
    rng = np.random.default_rng(5)
    wall = np.repeat(rng.uniform([-6, -3, 12], [6, 3, 12.2], size=(600, 3))[:, None], L, 1)
    box0 = rng.uniform([-0.8, -0.5, 6.0], [0.8, 0.5, 6.2], size=(12, 3))
    box = np.stack([box0 + [0, -1.0 * t, 0] for t in range(L)], axis=1)
    tracks = _tracks_of({1: wall, 2: box}, poses, 0.2, rng)
    stale = rng.uniform([-0.8, -0.5, 6.0], [0.8, 0.5, 6.2], size=(300, 3))  # the box in frame 0
    points = np.concatenate([wall[:, 0], stale])
    tags = np.r_[np.ones(len(wall), np.int64), np.full(len(stale), 2)]
    rep = verify_regions(tracks, poses, _camera(), points, tags, np.zeros(len(tracks), bool), (W, H), SfmConfig(),
                         _id_maps(tracks, L))
    wall_row = {r["id"]: r for r in rep.rows}[1]
    assert wall_row["verdict"] == "static", wall_row
    # round 1 called the wall dynamic by depth order, behind the box's points; round 2
    # decided it without them
    (blame,) = rep.counts["depth_blame"]
    assert (blame["round"], blame["region"], blame["behind_points_of"]) == (1, 1, 2)
    assert blame["share"] == 1.0 and blame["fail_depth_order"] > 0.5
    assert rep.counts["depth_rounds"] == 2


def test_a_mover_its_own_tracks_pass_is_found_by_its_stale_points():
    """A mover along the epipolar lines passes reprojection and cheirality; when no static
    point lies behind it, depth order never judges it, so its own tracks say nothing about
    its motion. Region 2: a box (z = 6) sliding along x against the dolly (-0.5 m a frame),
    40 tracks that every test passes, its SfM points where it was in frame 0; the sparse
    model has wall points only right of the box's path (none hidden by it). Those stale
    points land on the wall in frames 2-4 and the wall's tracks there lie behind them. The
    wall is the larger region and static in the first pass: the box fails the visibility
    test (its points are not seen where they would be in front): they are dropped and the
    wall is decided again without them (the 600-frame synth courtyard: cubes sliding against
    the camera made the floor and the back wall dynamic this way). The box's own verdict
    still comes from its own tracks, which every test passes."""
    L = 5
    poses = _poses(L, step=(0.5, 0, 0), yaw_step=0.0)
    rng = np.random.default_rng(7)
    wall = np.repeat(rng.uniform([-6, -3, 12], [6, 3, 12.2], size=(600, 3))[:, None], L, 1)
    box0 = rng.uniform([-0.8, -0.5, 6.0], [0.8, 0.5, 6.2], size=(40, 3))
    box = np.stack([box0 + [-0.5 * t, 0, 0] for t in range(L)], axis=1)
    tracks = _tracks_of({1: wall, 2: box}, poses, 0.2, rng)
    stale = rng.uniform([-0.8, -0.5, 6.0], [0.8, 0.5, 6.2], size=(300, 3))
    right = wall[wall[:, 0, 0] > 2.0, 0]
    points = np.concatenate([right, stale])
    tags = np.r_[np.ones(len(right), np.int64), np.full(len(stale), 2)]
    rep = verify_regions(tracks, poses, _camera(), points, tags, np.zeros(len(tracks), bool), (W, H), SfmConfig(),
                         _id_maps(tracks, L))
    rows = {r["id"]: r for r in rep.rows}
    assert rows[2]["fail_reprojection"] == 0.0 and rows[2]["judged_depth_order"] < 20, rows[2]
    # round 1: every wall track judged against the box's points lies behind them (the wall
    # was seen where they would hide it), so the box's points are no static surface after it
    (vis,) = rep.counts["visibility_suspects"]
    assert (vis["round"], vis["region"]) == (1, 2) and vis["judged"] >= 20, vis
    assert vis["fail_visibility"] == 1.0, vis
    assert rows[1]["verdict"] == "static" and not rows[1]["judged_visibility"], rows[1]
    (blame,) = rep.counts["depth_blame"]
    assert (blame["round"], blame["region"], blame["behind_points_of"]) == (1, 1, 2)
    assert blame["fail_depth_order"] > 0.5


def test_depth_order_does_not_judge_a_region_on_a_sliver_of_its_tracks():
    """A rate over the few tracks depth order could judge describes those tracks, not the
    region. Region 1: a static wall (z = 12, 1500 tracks); region 2: a static, textured pillar
    in front (z = 6, 1600 tracks: more than the wall, so neither the blame nor the visibility
    test, which look at the smaller party, can drop its points). The sparse model also holds
    pairs of stray points tagged with the pillar (SfM outliers at its depth, beside it), which
    land on the wall's interior: the few wall tracks near them lie "behind" them. Under verify_depth_coverage (5 %) of the
    wall's tracks judged, depth order gives the wall no rate, and every other test passes it
    (on the 600-frame synth courtyard the back wall was called dynamic on 112 of 249k tracks,
    all behind one static region's points)."""
    L = 5
    poses = _poses(L, step=(0.5, 0, 0), yaw_step=0.0)
    rng = np.random.default_rng(11)
    wall = np.repeat(rng.uniform([-8, -5, 12], [10, 5, 12.2], size=(1500, 3))[:, None], L, 1)
    pillar = np.repeat(rng.uniform([-0.3, -2, 6.0], [0.3, 2, 6.1], size=(1600, 3))[:, None], L, 1)
    tracks = _tracks_of({1: wall, 2: pillar}, poses, 0.2, rng)
    centres = rng.uniform([1.5, -2, 6.0], [4.0, 2, 6.1], size=(12, 3))
    stray = np.concatenate([centres, centres + [0.005, 0.005, 0.0]])
    points = np.concatenate([wall[:, 0], pillar[:, 0], stray])
    tags = np.r_[np.ones(len(wall), np.int64), np.full(len(pillar) + len(stray), 2)]
    args = (tracks, poses, _camera(), points, tags, np.zeros(len(tracks), bool), (W, H))
    maps = _id_maps(tracks, L)
    rows = {r["id"]: r for r in verify_regions(*args, configure(SfmConfig, verify_depth_coverage=0.0), maps).rows}
    judged = rows[1]["judged_depth_order"]
    assert 20 <= judged < 0.05 * rows[1]["tracks"], rows[1]  # a sliver, but enough for a rate
    assert (rows[1]["verdict"], rows[1]["decided_by"]) == ("dynamic", "depth_order"), rows[1]
    assert rows[2]["verdict"] == "static", rows[2]
    rows = {r["id"]: r for r in verify_regions(*args, SfmConfig(), maps).rows}
    assert rows[1]["judged_depth_order"] == judged and rows[1]["fail_depth_order"] is None, rows[1]
    assert rows[1]["verdict"] == "static", rows[1]


def _turning(n: int, yaw_step: float = 0.03, pitch_step: float = 0.01) -> dict[int, np.ndarray]:
    """A camera at the origin that only turns (stage 04's rotation mode): t = 0."""
    out = {}
    for k in range(n):
        a, b = yaw_step * k, pitch_step * k
        Ry = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
        Rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
        T = np.eye(4)
        T[:3, :3] = Rx @ Ry
        out[k] = T
    return out


def test_triangulate_a_turning_camera_fits_directions_and_sees_a_slow_mover():
    """Views sharing a centre: the DLT's null space holds the centre itself, so the track is
    fitted as a direction; a static point's rays meet it exactly, a mover's stray from it."""
    L = 6
    poses = _turning(L)
    rng = np.random.default_rng(3)
    X = rng.uniform([-3, -2, 5], [3, 2, 20], size=(40, 3))
    Ts = np.stack([poses[t] for t in range(L)])[None].repeat(len(X), 0)
    valid = np.ones((len(X), L), bool)
    obs = np.stack([_project(poses[t], X)[0] for t in range(L)], axis=1)
    fit = triangulate((obs - K[:2, 2]) / F, valid, Ts[..., :3, :3], Ts[..., :3, 3], F)
    assert fit.at_infinity.all() and np.isinf(fit.depth).all()
    assert np.nanmax(fit.residual_px) < 1e-8
    # a point drifting 0.02 m a frame at 8 m: 0.75 px a frame, under a two-view threshold of
    # 0.84 px between neighbours, 3.75 px over the track
    Xm = np.stack([np.array([0.5, 0.2, 8.0]) + [0.02 * t, 0, 0] for t in range(L)])
    om = np.stack([_project(poses[t], Xm[t:t + 1])[0][0] for t in range(L)])[None]
    step = np.linalg.norm(np.diff(om[0] - np.stack([_project(poses[t], Xm[:1])[0][0] for t in range(L)]), axis=0), axis=1)
    assert (step < 0.84).all()
    fm = triangulate((om - K[:2, 2]) / F, valid[:1], Ts[:1, :, :3, :3], Ts[:1, :, :3, 3], F)
    assert fm.rms_px[0] > 0.9
    # with noise the static RMS is the noise (2 dof fitted from 2L coordinates)
    noisy = obs + rng.normal(0, 0.3, obs.shape)
    fn = triangulate((noisy - K[:2, 2]) / F, valid, Ts[..., :3, :3], Ts[..., :3, 3], F)
    assert 0.15 < float(np.median(fn.rms_px)) < 0.45


def test_verify_regions_with_a_turning_camera_judges_by_reprojection_alone():
    """Stage 04's rotation mode: no depth to test (no baseline, no real SfM points), so only
    the reprojection test speaks. Region 1: the static scene (noise reference); region 2: a
    slow mover each pair of neighbours passes; region 3: static, but called dynamic by the
    first pass (it is cleared)."""
    L = 8
    poses = _turning(L, yaw_step=0.02, pitch_step=0.005)
    rng = np.random.default_rng(4)

    def static(lo, hi, n):
        return np.repeat(rng.uniform(lo, hi, size=(n, 3))[:, None], L, axis=1)

    scene = static([-6, -3, 10], [6, 3, 30], 600)
    slow0 = rng.uniform([-1.0, -0.6, 7.0], [0.0, 0.4, 7.5], size=(150, 3))
    slow = np.stack([slow0 + [0.015 * t, 0.005 * t, 0] for t in range(L)], axis=1)
    cleared = static([1.0, -1.0, 6.0], [2.0, 0.0, 6.5], 150)
    tracks = _tracks_of({1: scene, 2: slow, 3: cleared}, poses, 0.3, rng)
    first_dyn = np.isin(tracks.region, [3])
    rep = verify_regions(tracks, poses, _camera(), np.zeros((0, 3)), np.zeros(0, np.int64), first_dyn,
                         (W, H), SfmConfig(), _id_maps(tracks, L))
    rows = {r["id"]: r for r in rep.rows}
    assert 0.15 < rep.noise["median_rms_px"] < 0.5
    assert rows[1]["verdict"] == "static"
    assert rows[2]["verdict"] == "dynamic" and rows[2]["decided_by"] == "reprojection"
    assert rows[3]["verdict"] == "static"
    for r in rows.values():  # nothing to judge depth by
        assert r["fail_cheirality"] is None and r["fail_depth_order"] is None
