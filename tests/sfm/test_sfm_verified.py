"""Stage 04's SfM side of the verification loop (sfm/verified.py): observations on new
dynamic pixels dropped before bundle adjustment, the profiles (the paper's has no
verification), the params' checks."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from dshgs.errors import DshgsError
from dshgs.pipeline.config import load_pipeline
from dshgs.sfm.reconstruction import SfmResult
from dshgs.params import check
from dshgs.sfm.config import SfmConfig
from dshgs.sfm.verified import drop_dynamic_observations, rerun_bundle_adjustment, with_focal

REPO = Path(__file__).resolve().parents[2]


def test_drop_dynamic_observations_deletes_points_on_the_new_masks():
    rec = pycolmap.Reconstruction()
    rec.add_camera(pycolmap.Camera(model="PINHOLE", width=40, height=30,
                                   params=[30, 30, 20, 15], camera_id=1))
    names = ["00000.png", "00001.png", "00002.png"]
    for k, name in enumerate(names, start=1):
        rig = pycolmap.Rig(rig_id=k)
        rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, 1))
        rec.add_rig(rig)
        frame = pycolmap.Frame(frame_id=k, rig_id=k)
        frame.add_data_id(pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, 1), k))
        frame.rig_from_world = pycolmap.Rigid3d()
        rec.add_frame(frame)
        im = pycolmap.Image(name=name, image_id=k, camera_id=1, frame_id=k)
        im.points2D = pycolmap.Point2DList([pycolmap.Point2D(np.array([5.5, 5.5])),
                                            pycolmap.Point2D(np.array([30.5, 20.5]))])
        rec.add_image(im)
        rec.register_frame(k)
    for p2 in (0, 1):  # point 0 seen at (5,5) in every image, point 1 at (30,20)
        rec.add_point3D(np.array([0.0, 0.0, 5.0 + p2]),
                        pycolmap.Track([pycolmap.TrackElement(k, p2) for k in (1, 2, 3)]),
                        np.zeros(3, np.uint8))
    masks = [np.zeros((30, 40), bool) for _ in names]
    masks[0][20, 30] = True   # point 1's pixel in image 1: one observation goes
    for m in masks[1:]:
        m[5, 5] = True        # point 0's pixel in images 2 and 3: it keeps 1 -> deleted
    got = drop_dynamic_observations(rec, masks, names, dilate_px=0)
    assert got == {"observations": 3, "points": 1}
    (pt,) = rec.points3D.values()
    assert pt.track.length() == 2 and pt.xyz[2] == 6.0


def _three_view_model(camera: pycolmap.Camera | None = None):
    """(rec, w2c, names, centres, good): 30 points seen from three frames (centres 0, 1 mm and
    1 m along x) and one point seen from the two nearby frames only, exact projections by a
    PINHOLE f = 300 at 320x240; `camera` replaces the model's camera (same size)."""
    f, W, H = 300.0, 320, 240
    rec = pycolmap.Reconstruction()
    rec.add_camera(camera or pycolmap.Camera(model="PINHOLE", width=W, height=H,
                                             params=[f, f, W / 2, H / 2], camera_id=1))
    centres = [np.array([0.0, 0, 0]), np.array([0.001, 0, 0]), np.array([1.0, 0, 0])]
    rng = np.random.default_rng(3)
    good = rng.uniform([-1, -1, 5], [2, 1, 7], size=(30, 3))
    bad = np.array([[0.5, 0.2, 6.0]])
    names = [f"{k:05d}.png" for k in range(3)]
    for k, (name, c) in enumerate(zip(names, centres), start=1):
        rig = pycolmap.Rig(rig_id=k)
        rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, 1))
        rec.add_rig(rig)
        frame = pycolmap.Frame(frame_id=k, rig_id=k)
        frame.add_data_id(pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, 1), k))
        frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(), -c)
        rec.add_frame(frame)
        X = np.concatenate([good, bad]) - c
        im = pycolmap.Image(name=name, image_id=k, camera_id=1, frame_id=k)
        im.points2D = pycolmap.Point2DList([pycolmap.Point2D(x[:2] / x[2] * f + [W / 2, H / 2]) for x in X])
        rec.add_image(im)
        rec.register_frame(k)
    for n, X in enumerate(good):
        rec.add_point3D(X, pycolmap.Track([pycolmap.TrackElement(k, n) for k in (1, 2, 3)]), np.zeros(3, np.uint8))
    rec.add_point3D(bad[0], pycolmap.Track([pycolmap.TrackElement(k, len(good)) for k in (1, 2)]),
                    np.zeros(3, np.uint8))
    w2c = []
    for c in centres:
        T = np.eye(4)
        T[:3, 3] = -c
        w2c.append(T)
    return rec, w2c, names, centres, good


def test_rerun_bundle_adjustment_first_drops_points_two_nearby_frames_cannot_fix():
    """After observations are dropped, a point may be left seen from two frames 1 mm apart
    (a slow camera): its depth is free in the normal equations, which on the 600-frame
    courtyard made every LM step fail. rerun_bundle_adjustment removes it first, as COLMAP's
    mapper does after each bundle adjustment (triangulation angle < 1.5 deg); a point seen
    across the 1 m baseline stays, and the poses come back unchanged (exact data)."""
    rec, w2c, names, centres, good = _three_view_model()
    res = SfmResult("incremental", rec, w2c, [f"frames/{n}" for n in names], (320, 240), None,
                    {"camera": {"K_source": "source"}})
    info = rerun_bundle_adjustment(res)
    assert info["filtered_observations"] == 2 and rec.num_points3D() == len(good)
    for T, c in zip(res.world_to_camera, centres):
        np.testing.assert_allclose(T[:3, 3], -c, atol=1e-6)


@pytest.mark.parametrize("refined", [True, False])
def test_rerun_bundle_adjustment_keeps_a_held_guessed_K(refined):
    """A guessed K is refined by the verification's bundle adjustment as by the mapper, unless
    the mapper ladder held it (registration.json camera.refined false: refining it had come
    out bogus, DAVIS bmx-trees). The data pull a focal of 310 px away from 300 px when refined."""
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=320, height=240, params=[310.0, 160.0, 120.0, 0.0],
                          camera_id=1)
    rec, w2c, names, _, _ = _three_view_model(cam)
    res = SfmResult("incremental", rec, w2c, [f"frames/{n}" for n in names], (320, 240), None,
                    {"camera": {"K_source": "guess", "refined": refined}})
    rerun_bundle_adjustment(res)
    focal = rec.cameras[1].params[0]
    if refined:
        assert abs(focal - 310.0) > 0.5, focal
    else:
        assert focal == 310.0


def test_paper_profile_turns_verification_off():
    pipe = load_pipeline(REPO / "pipeline.yaml")
    assert pipe.resolve("cpu")["04_sfm"]["verify"] is True
    assert pipe.resolve("paper")["04_sfm"]["verify"] is False
    assert sorted(pipe.stages["04_sfm"].needs) == ["01_sam2", "02_roma", "03_classify", "source"]


@pytest.mark.parametrize("bad", [{"verify_track_len": 2}, {"verify_regions": "pixels"},
                                 {"verify_static_frac": 0.6}, {"verify_noise_k": -1}])
def test_bad_verify_params_are_one_line_errors(bad):
    with pytest.raises(DshgsError, match="04_sfm param"):
        check(SfmConfig, bad, "04_sfm")


def test_with_focal_keeps_a_guess_refinable():
    cam = with_focal({"width": 100, "height": 50, "K": None, "K_source": "guess"}, 60.0)
    assert cam["K"] == [[60.0, 0.0, 50.0], [0.0, 60.0, 25.0], [0.0, 0.0, 1.0]]
    assert cam["K_source"] == "guess"
