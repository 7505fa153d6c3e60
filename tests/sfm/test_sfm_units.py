"""Stage 04 pieces against exact references: camera, masks, motion verdicts on a hand-made
COLMAP database, rotation recovery from homographies, depth-guess points, normalisation."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pycolmap
import pytest

from dshgs.errors import DshgsError
from dshgs.params import check, configure
from dshgs.sfm.config import SfmConfig
from dshgs.sfm.reconstruction import resolve_threads
from dshgs.sfm import degenerate as dg
from dshgs.sfm.camera import CameraSpec, K_of, camera_spec
from dshgs.sfm.masks import colmap_mask_path, dilate, write_colmap_masks
from dshgs.geometry.normalization import scene_normalization
from dshgs.sfm.plot import plot_trajectory, top_down_basis

K_TRUE = np.array([[300.0, 0, 160.0], [0, 300.0, 120.0], [0, 0, 1.0]])
SIZE = (320, 240)


def _rot(axis: str, deg: float) -> np.ndarray:
    return cv2.Rodrigues(np.radians(deg) * np.eye(3)["xyz".index(axis)])[0]


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra @ Rb.T) - 1) / 2, -1, 1))))


# --------------------------------------------------------------------------- camera

def test_camera_spec_known_guess_and_distortion():
    cam = {"width": 320, "height": 240, "K": K_TRUE.tolist(), "K_source": "source"}
    known = camera_spec(cam)
    assert (known.model, known.known, known.refine) == ("PINHOLE", True, False)
    assert known.params == (300.0, 300.0, 160.0, 120.0)
    np.testing.assert_allclose(K_of(known.colmap_camera()), K_TRUE)
    assert camera_spec(cam, refine_intrinsics=True).refine

    guess = camera_spec({**cam, "K_source": "guess"})
    assert (guess.model, guess.known, guess.refine) == ("SIMPLE_RADIAL", False, True)
    assert guess.params == (300.0, 160.0, 120.0, 0.0)
    # no K at all: COLMAP's own guess, 1.2 * the longer side
    assert camera_spec({"width": 320, "height": 240, "K": None}).params[0] == pytest.approx(384.0)

    dist = camera_spec({**cam, "distortion": [0.1, -0.02, 0.001, 0.002, 0.0]})
    assert dist.model == "OPENCV" and dist.params[4:] == (0.1, -0.02, 0.001, 0.002)
    full = camera_spec({**cam, "distortion": [0.1, -0.02, 0.001, 0.002, 0.003]})
    assert full.model == "FULL_OPENCV" and full.params[8] == 0.003
    with pytest.raises(DshgsError, match="cannot hold"):
        camera_spec({**cam, "distortion": [0.1, 0, 0, 0, 0]}, model="PINHOLE")
    with pytest.raises(DshgsError, match="camera_model"):
        camera_spec(cam, model="FISHEYE")


def test_check_params_names_the_key():
    assert configure(SfmConfig).matcher == "auto"
    with pytest.raises(DshgsError, match="matcher"):
        check(SfmConfig, {"matcher": "vocab"}, "04_sfm")
    with pytest.raises(DshgsError, match="depth_guess"):
        check(SfmConfig, {"depth_guess": 0.0}, "04_sfm")
    assert resolve_threads(SfmConfig(num_threads=0)).num_threads >= 1


# --------------------------------------------------------------------------- masks

def test_colmap_masks_are_inverted_dilated_and_named_like_colmap(tmp_path):
    dyn = tmp_path / "dyn"
    dyn.mkdir()
    m = np.zeros((40, 60), np.uint8)
    m[20, 30] = 255
    cv2.imwrite(str(dyn / "00000.png"), m)
    cv2.imwrite(str(dyn / "00001.png"), np.zeros_like(m))
    out = tmp_path / "colmap"
    fr = write_colmap_masks(dyn, ["a.png", "b.png"], (60, 40), out, dilate_px=3)
    assert colmap_mask_path(out, "a.png").name == "a.png.png"
    got = cv2.imread(str(out / "a.png.png"), cv2.IMREAD_GRAYSCALE)
    yy, xx = np.mgrid[:40, :60]
    r2 = (xx - 30) ** 2 + (yy - 20) ** 2
    ignored = got == 0
    assert ignored[r2 <= 9].all()          # the whole disc of radius 3 is ignored ...
    assert not ignored[r2 > 10].any()      # ... and nothing beyond its digital rim
    assert fr[0] == pytest.approx(ignored.mean()) and fr[1] == 0.0
    assert set(np.unique(cv2.imread(str(out / "b.png.png"), 0))) == {255}
    with pytest.raises(DshgsError, match="missing"):
        write_colmap_masks(dyn, ["a.png", "b.png", "c.png"], (60, 40), out, 3)
    with pytest.raises(DshgsError, match="re-run 03_classify"):
        write_colmap_masks(dyn, ["a.png"], (61, 40), out, 3)
    assert dilate(np.zeros((5, 5), bool), 0).sum() == 0


# --------------------------------------------------------------------------- motion verdicts

def _points(rng, n):
    return np.c_[rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(4, 12, n)]


def _project(X, R, t):
    x = (X @ R.T + t) @ K_TRUE.T
    return x[:, :2] / x[:, 2:3]


def _database(tmp_path, motion: str, n: int = 8, seed: int = 0):
    """A COLMAP database with exact keypoints of 400 points (+0.2 px noise) and 10% wrong
    matches, for cameras that stay put, rotate about their centre, or translate."""
    rng = np.random.default_rng(seed)
    X = _points(rng, 400)
    poses = []
    for i in range(n):
        if motion == "fixed":
            R, t = np.eye(3), np.zeros(3)
        elif motion == "rotation":
            R, t = _rot("y", 2.5 * i) @ _rot("x", 0.6 * i), np.zeros(3)
        else:
            R, t = _rot("y", -1.0 * i), np.array([-0.25 * i, 0.02 * i, 0.05 * i])
        poses.append((R, t))
    path = tmp_path / f"{motion}.db"
    db = pycolmap.Database.open(str(path))
    cid = db.write_camera(pycolmap.Camera(model="PINHOLE", width=SIZE[0], height=SIZE[1],
                                          params=[300.0, 300.0, 160.0, 120.0]))
    ids = []
    for i, (R, t) in enumerate(poses):
        iid = db.write_image(pycolmap.Image(name=f"{i:05d}.png", camera_id=cid))
        ids.append(iid)
        xy = _project(X, R, t) + rng.normal(0, 0.2, (len(X), 2))
        db.write_keypoints(iid, xy.astype(np.float32))
    for i in range(n):
        for j in range(i + 1, n):
            m = np.c_[np.arange(len(X)), np.arange(len(X))]
            wrong = rng.choice(len(X), len(X) // 10, replace=False)
            m[wrong, 1] = rng.permutation(m[wrong, 1])
            db.write_matches(ids[i], ids[j], m.astype(np.uint32))
    db.close()
    return path, [f"{i:05d}.png" for i in range(n)], [R for R, _ in poses]


@pytest.mark.parametrize("motion,verdict", [("fixed", "fixed"), ("rotation", "rotation"),
                                            ("translation", "general")])
def test_motion_verdicts(tmp_path, motion, verdict):
    path, names, _ = _database(tmp_path, motion)
    rep = dg.analyse_motion(path, names, SIZE)
    assert rep.verdict == verdict, rep.why
    assert len(rep.pairs) >= 4
    json.dumps(rep.to_json())  # registration.json must be able to hold it
    if motion == "translation":
        assert max(p.homography_share for p in rep.pairs) < dg.ROTATION_SHARE
    assert rep.suggests_rotation() == (motion != "translation")


def test_rotations_and_focal_from_homographies(tmp_path):
    path, names, R_true = _database(tmp_path, "rotation", n=8)
    near = dg.pair_homographies(path, names, SIZE, max_gap=3)
    assert (0, 1) in near and (0, 3) in near and (0, 4) not in near
    Hs = dg.pair_homographies(path, names, SIZE)   # ROTATION_MAX_GAP >= 7: every pair here
    assert len(Hs) == 8 * 7 // 2
    guess = K_TRUE.copy()
    guess[0, 0] = guess[1, 1] = 1.2 * max(SIZE)
    f, trusted = dg.self_calibrate_focal(list(Hs.values()), guess)
    assert trusted and f == pytest.approx(300.0, rel=0.01)
    R = dg.chain_rotations(Hs, K_TRUE, len(names))
    for i in range(len(names)):
        # frame 0 is the identity, so these are directly comparable
        assert _angle_deg(R[i], R_true[i] @ R_true[0].T) < 0.1


def test_self_calibration_on_exact_homographies_and_its_refusal():
    Hs = [K_TRUE @ _rot("y", 4.0 * k) @ _rot("x", 1.5 * k) @ np.linalg.inv(K_TRUE) for k in (1, 2, 3)]
    guess = K_TRUE.copy()
    guess[0, 0] = guess[1, 1] = 500.0
    f, trusted = dg.self_calibrate_focal(Hs, guess)
    assert trusted and f == pytest.approx(300.0, rel=2e-3)
    # No rotation at all: every focal length fits, so the guess stays.
    f, trusted = dg.self_calibrate_focal([np.eye(3)], guess)
    assert not trusted and f == 500.0


def test_chain_rotations_is_exact_on_exact_homographies():
    R_true = [_rot("y", 3.0 * i) @ _rot("z", 0.5 * i) for i in range(5)]
    Hs = {(i, j): K_TRUE @ R_true[j] @ R_true[i].T @ np.linalg.inv(K_TRUE)
          for i in range(5) for j in range(i + 1, min(5, i + 4))}
    del Hs[(2, 3)]  # frame 3 still links through frames 0 and 1
    R = dg.chain_rotations(Hs, K_TRUE, 6)
    for i in range(5):
        np.testing.assert_allclose(R[i], R_true[i] @ R_true[0].T, atol=1e-9)
    assert R[5] is None  # nothing links frame 5


def test_transfer_error_is_exact():
    H = np.array([[1.0, 0, 2.0], [0, 1.0, -1.0], [0, 0, 1.0]])
    x1 = np.array([[0.0, 0.0], [10.0, 5.0]])
    x2 = np.array([[2.0, -1.0], [15.0, 4.0]])
    np.testing.assert_allclose(dg.transfer_error(H, x1, x2), [0.0, 3.0])


def test_depth_guess_points_reproject_and_respect_masks():
    img = np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8)
    static = np.ones((24, 32), bool)
    static[:, :16] = False
    K = np.array([[40.0, 0, 16.0], [0, 40.0, 12.0], [0, 0, 1.0]])
    R = _rot("y", 20.0)
    (xy, xyz, rgb), = dg.depth_guess_points([img], [static], K, [R], depth=2.5, max_points=200)
    assert len(xy) > 0 and np.all(xy[:, 0] >= 16.5)          # only static pixels
    np.testing.assert_allclose(np.linalg.norm(xyz, axis=1), 2.5)  # on the sphere of radius depth
    cam = xyz @ R.T
    proj = cam @ K.T
    np.testing.assert_allclose(proj[:, :2] / proj[:, 2:3], xy, atol=1e-9)
    cols, rows = (xy - 0.5).astype(int).T
    np.testing.assert_array_equal(rgb, img[rows, cols])


# --------------------------------------------------------------------------- normalisation, plot

def test_scene_normalization_bounds_cameras_and_most_points():
    rng = np.random.default_rng(0)
    C = np.c_[np.linspace(-1, 1, 10), np.zeros(10), np.zeros(10)] + [5.0, 2.0, -3.0]
    P = rng.normal([5.0, 2.0, 2.0], 1.0, (1000, 3))
    P[0] = [1e4, 0, 0]  # one far-off SfM outlier must not shrink the scene
    n = scene_normalization(C, P)
    c, s = np.array(n["center"]), n["scale"]
    assert np.linalg.norm((C - c) * s, axis=1).max() <= 1.0 + 1e-12
    inside = np.linalg.norm((P - c) * s, axis=1) <= 1.0 + 1e-12
    assert inside.mean() >= 0.96 and not inside[0]
    assert s > 0.05
    assert scene_normalization(np.zeros((3, 3)), np.zeros((0, 3))) == {"center": [0.0, 0.0, 0.0], "scale": 1.0}


def test_top_down_basis_and_plot(tmp_path):
    # OpenCV cameras looking along +x with y down = world -z: the ground is the x-y plane.
    R = np.array([[0, -1.0, 0], [0, 0, -1.0], [1.0, 0, 0]])
    T = np.eye(4)
    T[:3, :3] = R
    B = top_down_basis([T, T])
    np.testing.assert_allclose(B, [[0, -1.0, 0], [1.0, 0, 0]], atol=1e-12)
    path = tmp_path / "t.png"
    plot_trajectory(path, [T, None, T], np.zeros((5, 3)), np.zeros((5, 3), np.uint8), "t")
    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] > 100


def test_mapping_ladder_treats_a_model_without_points_as_failed(monkeypatch, tmp_path):
    """DAVIS car-roundabout: the incremental mapper's seed 0 returned 47 of 75 frames held by
    3 points. Such a model must not end the ladder: the next attempts run, the healthy one
    is kept, and registration.json lists every attempt with its points."""
    import logging

    from dshgs.sfm import colmap, reconstruction

    class Model:
        def __init__(self, frames, points):
            self.f, self.p = frames, points

        def num_reg_images(self):
            return self.f

        def num_points3D(self):
            return self.p

    answers = {("incremental", 0): Model(47, 3), ("incremental", 1): Model(30, 4000),
               ("incremental", 2): Model(60, 9000), ("global", 0): Model(75, 20000)}
    calls = []

    def fake(kind):
        def run(db, image_dir, out, spec, threads, seed, min_model, names, stop_when=None):
            calls.append((kind, seed))
            return ([answers[(kind, seed)]], None) if kind == "incremental" else [answers[(kind, seed)]]
        return run

    monkeypatch.setattr(colmap, "map_incremental", fake("incremental"))
    monkeypatch.setattr(colmap, "map_global", fake("global"))
    reg = {"warnings": [], "timings_s": {}}
    p = SfmConfig(mapper="incremental", mapper_retries=3, seed=0, num_threads=1)
    spec = CameraSpec("PINHOLE", (500.0, 500.0, 240.0, 135.0), 480, 270, known=True, refine=False)
    used, models, _ = reconstruction._map_with_retries(p, 37.5, tmp_path / "db", tmp_path, tmp_path, spec, 10,
                                                       reg, logging.getLogger("test"))
    # seed 0 is degenerate (3 < 10 x 47), seed 1 too few frames, seed 2 healthy and enough
    assert calls == [("incremental", 0), ("incremental", 1), ("incremental", 2)]
    assert used == "incremental" and models[0].num_reg_images() == 60
    att = reg["mapping_attempts"]
    assert [a["degenerate"] for a in att] == [True, False, False] and att[0]["points"] == 3
    # every incremental attempt degenerate: the global mapper is tried, and kept
    answers[("incremental", 2)] = Model(60, 100)
    calls.clear()
    reg = {"warnings": [], "timings_s": {}}
    used, models, _ = reconstruction._map_with_retries(p, 37.5, tmp_path / "db", tmp_path, tmp_path, spec, 10,
                                                       reg, logging.getLogger("test"))
    assert calls[-1] == ("global", 0) and used == "global" and models[0].num_reg_images() == 75


def test_bogus_camera_matches_colmaps_own_bounds():
    """bogus_camera says why, COLMAP's has_bogus_params says whether: the same verdict on
    either side of every bound (focal ratio 0.1 and 10 of the longer side, distortion 1)."""
    from dshgs.sfm.reconstruction import bogus_camera

    for f in (4.2, 47.0, 49.0, 576.0, 4790.0, 4810.0):
        for k in (0.0, 0.99, -1.01, 3.9):
            cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=480, height=270, params=[f, 240.0, 135.0, k])
            assert (bogus_camera(cam) is not None) == cam.has_bogus_params(0.1, 10.0, 1.0), (f, k)
    assert "focal 4.2 px" in bogus_camera(pycolmap.Camera(model="SIMPLE_RADIAL", width=480, height=270,
                                                          params=[4.2, 240.0, 135.0, 0.0]))


class FakeModel:
    """A mapped model as the ladder reads it: frames, 500 points per frame, one camera."""

    def __init__(self, frames, focal):
        self.f = frames
        self.cameras = {1: pycolmap.Camera(model="SIMPLE_RADIAL", width=480, height=270,
                                           params=[focal, 240.0, 135.0, 0.0])}

    def num_reg_images(self):
        return self.f

    def num_points3D(self):
        return 500 * self.f


def test_bogus_rule_waits_for_a_grown_model():
    """_bogus_once_grown: a bogus focal (0.009 x the longer side, DAVIS bmx-trees) stops the
    run once the model holds `min_images` frames, not before (a young model's focal swings)."""
    from dshgs.sfm import reconstruction

    rule = reconstruction._bogus_once_grown(10)
    assert rule(FakeModel(9, 4.3)) is None
    assert "focal 4.3 px" in rule(FakeModel(10, 4.3))
    assert rule(FakeModel(40, 576.0)) is None


def test_mapping_ladder_holds_a_guessed_K_after_a_bogus_self_calibration(monkeypatch, tmp_path):
    """DAVIS bmx-trees: refining the guessed focal while mapping ran off (4 px in the largest
    model, 3076 px with distortion 3.9 in another) and 19 of 80 frames were registered;
    held at the guess, the same mapper and seed registered 80. The ladder must repeat the
    failed attempt with K held, keep it held, and return the spec it used."""
    import logging

    from dshgs.sfm import colmap, reconstruction

    calls = []

    def run(db, image_dir, out, spec, threads, seed, min_model, names, stop_when=None):
        calls.append((seed, spec.refine))
        if spec.refine:
            return [FakeModel(19, 4.2)], None
        return [FakeModel(80, spec.params[0])], None

    monkeypatch.setattr(colmap, "map_incremental", run)
    p = SfmConfig(mapper="incremental", mapper_retries=3, seed=0, num_threads=1)
    guess = CameraSpec("SIMPLE_RADIAL", (576.0, 240.0, 135.0, 0.0), 480, 270, known=False, refine=True)
    reg = {"warnings": [], "timings_s": {}}
    used, models, spec = reconstruction._map_with_retries(p, 40, tmp_path / "db", tmp_path, tmp_path, guess, 10,
                                                          reg, logging.getLogger("test"))
    assert calls == [(0, True), (0, False)]
    assert used == "incremental" and models[0].num_reg_images() == 80 and spec.refine is False
    assert spec.params == guess.params
    att = reg["mapping_attempts"]
    assert [a["intrinsics"] for a in att] == ["refined", "held at the guess"]
    assert "focal 4.2 px" in att[0]["bogus_camera"] and att[1]["bogus_camera"] is None
    # a bogus camera does not count, however many frames it holds: 80 frames at 4.2 px
    calls.clear()
    monkeypatch.setattr(colmap, "map_incremental", lambda db, i, o, spec, t, seed, m, n, stop_when=None: calls.append(
        (seed, spec.refine)) or ([FakeModel(80, 4.2 if spec.refine else spec.params[0])], None))
    used, models, spec = reconstruction._map_with_retries(p, 40, tmp_path / "db", tmp_path, tmp_path, guess, 10,
                                                          {"warnings": [], "timings_s": {}},
                                                          logging.getLogger("test"))
    assert calls == [(0, True), (0, False)] and spec.refine is False
    assert models[0].cameras[1].params[0] == 576.0
    # the mapper stopped early (colmap.map_incremental's stop_when, on a grown model's bogus
    # camera): the attempt counts as bogus with that reason, whatever its model says now, and
    # is made again with K held; only an attempt refining a guessed K is watched
    calls.clear()
    watched = []

    def stopping(db, i, o, spec, t, seed, m, n, stop_when=None):
        calls.append((seed, spec.refine))
        watched.append(stop_when is not None)
        if spec.refine:
            return [FakeModel(11, 600.0)], "distortion 1.8 (focal 2202 px)"
        return [FakeModel(80, spec.params[0])], None

    monkeypatch.setattr(colmap, "map_incremental", stopping)
    reg = {"warnings": [], "timings_s": {}}
    used, models, spec = reconstruction._map_with_retries(p, 40, tmp_path / "db", tmp_path, tmp_path, guess, 10,
                                                          reg, logging.getLogger("test"))
    assert calls == [(0, True), (0, False)] and watched == [True, False] and spec.refine is False
    att = reg["mapping_attempts"]
    assert [a["stopped_early"] for a in att] == [True, False]
    assert att[0]["bogus_camera"] == "distortion 1.8 (focal 2202 px)" and models[0].num_reg_images() == 80
    assert "(stopped early)" in reg["warnings"][0]
    # a failed attempt whose camera is plausible goes on with the seeds, K still refined
    calls.clear()
    monkeypatch.setattr(colmap, "map_incremental",
                        lambda db, i, o, spec, t, seed, m, n, stop_when=None: calls.append((seed, spec.refine))
                        or ([FakeModel(19, 600.0)], None))
    monkeypatch.setattr(colmap, "map_global", lambda *a: [FakeModel(10, 600.0)])
    (tmp_path / "db").write_bytes(b"")  # the global attempt maps a copy of the database
    reconstruction._map_with_retries(p, 40, tmp_path / "db", tmp_path, tmp_path, guess, 10,
                                     {"warnings": [], "timings_s": {}}, logging.getLogger("test"))
    assert calls == [(0, True), (1, True), (2, True)]


def test_pose_confidence_flags_weak_and_interpolated_frames_and_k_provenance():
    from dshgs.sfm.reconstruction import k_provenance, pose_confidence

    sources = ["sfm", "sfm", "registered", "interpolated", None, "sfm", "sfm"]
    obs = [400, 380, 50, 0, 0, 90, 29]
    # median of the registered frames' support 90 -> floor max(30, 22.5): 29 is weak
    assert pose_confidence(sources, obs) == ["ok", "ok", "ok", "interpolated", "none", "ok", "weak"]
    # median 400 -> floor max(30, 100): a frame on 50 observations is weak beside them
    assert pose_confidence(["sfm"] * 4, [400, 400, 420, 50]) == ["ok", "ok", "ok", "weak"]
    assert pose_confidence(["sfm", "sfm"], [29, 31]) == ["weak", "ok"]   # the absolute floor, 30
    assert pose_confidence([None, "interpolated"], [0, 0]) == ["none", "interpolated"]
    assert k_provenance({"K_source": "source", "refined": False}) == "given"
    assert k_provenance({"K_source": "source", "refined": True}) == "estimated"   # refine_intrinsics
    assert k_provenance({"K_source": "guess", "refined": True}) == "estimated"
    assert k_provenance({"K_source": "guess", "refined": False}) == "guessed"    # held at the guess
