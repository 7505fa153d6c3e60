"""Stage 04 end to end on a dshgs.synth courtyard (moving camera, two moving boxes), with the
ground-truth dynamic masks standing in for stage 03: every frame registered, poses within
0.5 degree / 1% ATE of the truth after Sim3, and no 3D point on a moving object."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dshgs import io, synth
from dshgs.eval.pose import pose_errors
from dshgs.sfm import colmap
from dshgs.sfm.camera import camera_spec
from dshgs.sfm.masks import keypoints_on_masked_pixels, write_colmap_masks
from dshgs.stage import Context

from sfm_testscene import make_source
from stage_module import stage_module


FRAMES, SIZE = 20, (256, 144)


def _stage():
    return stage_module("04_sfm")


@pytest.fixture(scope="module")
def courtyard(tmp_path_factory):
    root = tmp_path_factory.mktemp("sfm_courtyard")
    scene = synth.generate("courtyard", root / "scene", frames=FRAMES, size=SIZE, seed=0, progress=False)
    src = make_source(scene, root / "source")
    m03 = root / "03_classify"
    m03.mkdir()
    (m03 / "masks").symlink_to(scene / "masks", target_is_directory=True)
    out = root / "04_sfm"
    stage = _stage()
    ctx = Context(out=out, inputs={"source": src, "03_classify": m03}, params=dict(stage.PARAMS),
                  show_progress=False)
    counts = stage.run(ctx)
    return {"scene": scene, "src": src, "out": out, "counts": counts, "stage": stage}


def test_every_frame_registered_and_poses_match_ground_truth(courtyard):
    out, scene = courtyard["out"], courtyard["scene"]
    assert courtyard["counts"]["registered"] == FRAMES and courtyard["counts"]["frames"] == FRAMES
    est = io.read_json(out / "cameras.json")
    gt = io.read_json(scene / "cameras.json")
    assert [f["file"] for f in est["frames"]] == [f"frames/{i:05d}.png" for i in range(FRAMES)]
    err = pose_errors([f["world_to_camera"] for f in est["frames"]],
                      [f["world_to_camera"] for f in gt["frames"]])
    assert err["registered"] == FRAMES
    assert err["rot_err_deg"] < 0.5 and err["rot_err_deg_max"] < 1.0
    assert err["ate_rel"] < 0.01
    # The guessed focal length (1.2 * 256 = 307 px) was refined to the true one (222 px).
    assert est["K"][0][0] == pytest.approx(gt["K"][0][0], rel=0.02)
    assert est["K"][0][2] == gt["K"][0][2] and est["K"][1][2] == gt["K"][1][2]


def test_no_3d_point_comes_from_a_moving_object(courtyard):
    rec = io.read_colmap(courtyard["out"] / "sparse")
    assert rec.num_points3D() > 300
    masks = {p.name: io.read_mask(p) for p in (courtyard["scene"] / "masks").glob("*.png")}
    assert sum(m.sum() for m in masks.values()) > 0.05 * FRAMES * SIZE[0] * SIZE[1]  # movers are big
    on_movers = 0
    for p in rec.points3D.values():
        for el in p.track.elements:
            im = rec.images[el.image_id]
            uv = im.project_point(p.xyz)
            m = masks[im.name]
            c, r = int(np.floor(uv[0])), int(np.floor(uv[1]))
            on_movers += bool(0 <= r < m.shape[0] and 0 <= c < m.shape[1] and m[r, c])
    assert on_movers == 0
    reg = io.read_json(courtyard["out"] / "registration.json")
    assert reg["masks"]["used"] and reg["masks"]["keypoints_on_masked_pixels"] == 0


def test_without_masks_keypoints_do_land_on_the_movers(courtyard, tmp_path):
    """The check above can fail: unmasked SIFT finds many keypoints on the boxes."""
    scene = courtyard["scene"]
    names = [f"{i:05d}.png" for i in range(FRAMES)][:4]
    spec = camera_spec(io.read_json(courtyard["src"] / "camera.json"))
    check = tmp_path / "gt_masks"
    write_colmap_masks(scene / "masks", names, SIZE, check, dilate_px=0)
    colmap.extract(tmp_path / "plain.db", scene / "frames", names, spec, None, 4096, 2)
    assert sum(keypoints_on_masked_pixels(tmp_path / "plain.db", check).values()) > 50


def test_outputs_follow_the_agreed_formats(courtyard):
    out = courtyard["out"]
    for name in courtyard["stage"].OUTPUTS:
        assert (out / name).exists(), name
    rec = io.read_colmap(out / "sparse")
    assert rec.num_reg_images() == FRAMES and len(rec.cameras) == 1
    cams = io.read_json(out / "cameras.json")
    assert (cams["width"], cams["height"]) == SIZE
    assert cams["colmap_camera"]["model"] == "SIMPLE_RADIAL"
    # cameras.json and the binary model agree on every pose (OpenCV world_to_camera).
    for fr in cams["frames"]:
        im = rec.find_image_with_name(Path(fr["file"]).name)
        T = np.asarray(fr["world_to_camera"])
        assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
        np.testing.assert_allclose(T[:3], im.cam_from_world().matrix(), atol=1e-12)
        # its support is the model's own: observations and their mean reprojection error
        errs = [np.linalg.norm(p.xy - rec.cameras[im.camera_id].img_from_cam(
                    im.cam_from_world() * rec.points3D[p.point3D_id].xyz))
                for p in im.points2D if p.has_point3D()]
        assert fr["observations"] == len(errs) > 30 and fr["confidence"] == "ok"
        assert fr["reprojection_error_px"] == pytest.approx(np.mean(errs), rel=1e-6)
    assert cams["K_source"] == "estimated"  # a guessed K, refined by bundle adjustment
    # normalization puts every camera and the bulk of the points in the unit sphere
    norm = io.read_json(out / "normalization.json")
    c, s = np.array(norm["center"]), norm["scale"]
    centres = np.array([im.projection_center() for im in rec.images.values()])
    assert np.linalg.norm((centres - c) * s, axis=1).max() <= 1.0 + 1e-9
    pts = np.array([p.xyz for p in rec.points3D.values()])
    assert (np.linalg.norm((pts - c) * s, axis=1) <= 1.0 + 1e-9).mean() > 0.95
    reg = io.read_json(out / "registration.json")
    assert reg["mode"] == "incremental" and reg["points_from"] == "triangulation"
    assert reg["registered"] == FRAMES and reg["missing"] == []
    assert reg["matcher"] == "exhaustive" and reg["motion"]["verdict"] == "general"
    assert 0 < reg["reprojection_error_px"]["mean"] < 1.0
    assert reg["num_points"] == rec.num_points3D()
    assert all(f["registered"] and f["observations"] > 20 for f in reg["frames"])
    assert "timings_s" not in reg   # timings live in the manifest: the file is reproducible
    assert set(courtyard["counts"]["timings_s"]) >= {"extract", "match", "map"}
    assert courtyard["counts"]["deterministic"] is True and reg["determinism"]["num_threads"] == 1
    img = cv2.imread(str(out / "trajectory.png"))
    assert img is not None and img.shape[0] >= 400
    # rigid.json is written without the verification too (01/02 absent here): no objects
    rigid = io.read_json(out / "rigid.json")
    assert (rigid["format"], rigid["n_frames"], rigid["objects"]) == (1, FRAMES, [])


def test_incremental_mapper_stops_when_asked_and_returns_the_model_so_far(courtyard, tmp_path):
    """colmap.map_incremental's stop_when ends COLMAP's run from its registration callback:
    asked to stop at 6 frames, the one model holds exactly 6 (the full run holds all 20, as
    the fixture shows) and the reason comes back. The bogus-camera rule built on it
    (_bogus_once_grown) does not fire on this clip: its focal self-calibrates to the truth."""
    from dshgs.sfm import reconstruction

    frames = courtyard["src"] / "frames"
    names = sorted(f.name for f in frames.glob("*.png"))
    spec = camera_spec(io.read_json(courtyard["src"] / "camera.json"), "SIMPLE_RADIAL", True)
    db = tmp_path / "database.db"
    colmap.extract(db, frames, names, spec, None, 2000, 1)
    colmap.match(db, "exhaustive", 10, 1, 0)
    seen = []

    def six(model):
        seen.append(model.num_reg_images())
        return "six frames" if model.num_reg_images() >= 6 else None

    models, stopped = colmap.map_incremental(db, frames, tmp_path / "sparse", spec, 1, 0, 3, stop_when=six)
    assert stopped == "six frames" and len(models) == 1 and models[0].num_reg_images() == 6
    assert seen == [2, 3, 4, 5, 6]
    models, stopped = colmap.map_incremental(db, frames, tmp_path / "sparse_b", spec, 1, 0, 3,
                                             stop_when=reconstruction._bogus_once_grown(3))
    assert stopped is None and models[0].num_reg_images() == FRAMES

