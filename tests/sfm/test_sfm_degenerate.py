"""Stage 04's defined outcomes when SfM cannot work: a fixed camera (synth tripod), a camera
that only rotates (tests/sfm_testscene.py), and too few registered frames (an error)."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from dshgs import io
from dshgs.errors import DshgsError
from dshgs.eval.pose import pose_errors
from dshgs.stage import Context

from sfm_testscene import make_scene, make_source
from stage_module import stage_module



def _stage():
    return stage_module("04_sfm")


def _run(src: Path, out: Path, masks: Path | None = None, **params):
    stage = _stage()
    inputs = {"source": src}
    if masks is not None:
        (out.parent / "03").mkdir()
        (out.parent / "03" / "masks").symlink_to(masks, target_is_directory=True)
        inputs["03_classify"] = out.parent / "03"
    ctx = Context(out=out, inputs=inputs, params={**stage.PARAMS, **params}, show_progress=False)
    return stage.run(ctx)


def test_fixed_camera_gets_one_shared_pose_and_depth_guess_points(tmp_path, caplog):
    from dshgs import synth
    scene = synth.generate("tripod", tmp_path / "scene", frames=8, size=(256, 144), seed=0, progress=False)
    src = make_source(scene, tmp_path / "source")
    with caplog.at_level(logging.INFO, logger="dshgs.stage"):
        counts = _run(src, tmp_path / "out", masks=scene / "masks", depth_guess=3.0)
    assert (counts["registered"], counts["frames"]) == (8, 8) and counts["points"] > 1000
    assert counts["deterministic"] is True and set(counts["timings_s"]) >= {"extract", "match", "map"}
    reg = io.read_json(tmp_path / "out" / "registration.json")
    assert reg["mode"] == "fixed" and reg["points_from"] == "depth_guess"
    assert reg["motion"]["verdict"] == "fixed" and reg["motion"]["static_share"] == 1.0
    assert any("NOT triangulated" in w for w in reg["warnings"])
    assert "does not move" in caplog.text
    cams = io.read_json(tmp_path / "out" / "cameras.json")
    for fr in cams["frames"]:
        np.testing.assert_array_equal(fr["world_to_camera"], np.eye(4))
    rec = io.read_colmap(tmp_path / "out" / "sparse")
    pts = np.array([p.xyz for p in rec.points3D.values()])
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 3.0)
    # Each point takes its colour from the first keyframe (0, 4, 7) where its pixel is static,
    # so a mover in frame 0 leaves no hole and no colour of its own.
    from dshgs.sfm.masks import dilate

    keys = [0, 4, 7]
    frames = [io.read_image(scene / "frames" / f"{k:05d}.png") for k in keys]
    static = [~dilate(io.read_mask(scene / "masks" / f"{k:05d}.png"), 4) for k in keys]
    im0 = rec.find_image_with_name("00000.png")
    obs = [p for p in im0.points2D if p.has_point3D()]
    assert len(obs) == rec.num_points3D()
    filled = 0
    for p in obs:
        c, r = (np.floor(p.xy)).astype(int)
        first = next(k for k in range(3) if static[k][r, c])
        np.testing.assert_array_equal(rec.points3D[p.point3D_id].color, frames[first][r, c])
        filled += first > 0
    assert filled > 20  # frame 0's mover really was filled from later keyframes
    norm = io.read_json(tmp_path / "out" / "normalization.json")
    d = np.linalg.norm((pts - norm["center"]) * norm["scale"], axis=1)
    assert (d <= 1 + 1e-9).mean() >= 0.96 and d[d <= 1 + 1e-9].max() == pytest.approx(1.0)
    # a point left black (the mapper's colour lost on the way) takes its image's colour; the
    # others keep the static keyframe's (reconstruction.colour_uncoloured_points)
    from dshgs.sfm.reconstruction import colour_uncoloured_points

    p0, p1 = obs[0], obs[1]
    before = np.array(rec.points3D[p1.point3D_id].color)
    rec.points3D[p0.point3D_id].color = np.zeros(3, np.uint8)
    assert colour_uncoloured_points(rec, scene / "frames") == 1
    c, r = np.floor(p0.xy).astype(int)
    np.testing.assert_allclose(rec.points3D[p0.point3D_id].color, frames[0][r, c], atol=1)
    np.testing.assert_array_equal(rec.points3D[p1.point3D_id].color, before)
    assert colour_uncoloured_points(rec, scene / "frames") == 0


def test_rotating_camera_gets_rotation_only_poses_and_a_self_calibrated_focal(tmp_path):
    src, scene = make_scene(tmp_path / "rot", motion="rotate", frames=10, K_source="guess")
    counts = _run(src, tmp_path / "out", masks=scene / "masks")
    assert counts["registered"] == 10
    reg = io.read_json(tmp_path / "out" / "registration.json")
    assert reg["mode"] == "rotation" and reg["points_from"] == "depth_guess"
    assert any("self-calibrated" in w for w in reg["warnings"])
    cams = io.read_json(tmp_path / "out" / "cameras.json")
    gt = io.read_json(scene / "cameras.json")
    assert cams["K"][0][0] == pytest.approx(gt["K"][0][0], rel=0.02)  # guess was 1.5x too long
    est = [np.asarray(f["world_to_camera"]) for f in cams["frames"]]
    assert all(np.allclose(T[:3, 3], 0.0) for T in est)               # one centre, no translation
    err = pose_errors(est, [f["world_to_camera"] for f in gt["frames"]])
    # refined jointly over every linked pair (rotation_ba.py): 0.0075 deg mean, 0.014 max here;
    # chained frame to frame (rotation_refine false) they were 0.028 and 0.046
    assert err["rot_err_deg"] < 0.015 and err["rot_err_deg_max"] < 0.03, err
    ba = reg["rotation_refine"]
    assert ba["refined"] and ba["focal_refined"] and ba["median_px_after"] < 0.7 * ba["median_px_before"]


def test_too_few_registered_frames_is_an_error_that_says_what_to_try(tmp_path):
    # Independent noise images: features, but no geometry links any two frames.
    rng = np.random.default_rng(0)
    src = tmp_path / "source"
    for i in range(6):
        io.write_image(src / "frames" / f"{i:05d}.png", rng.integers(0, 255, (96, 128, 3), dtype=np.uint8))
    io.write_json(src / "camera.json", {"width": 128, "height": 96, "fps": 10, "K": None,
                                        "K_source": "guess", "world_to_camera": None})
    with pytest.raises(DshgsError, match=r"registered only 0/6 frames.*matcher=exhaustive"):
        _run(src, tmp_path / "out")
    assert not (tmp_path / "out" / "cameras.json").exists()


def test_forced_outcome_and_bad_input(tmp_path):
    src, scene = make_scene(tmp_path / "orbit", motion="fixed", frames=4, moving_box=False)
    counts = _run(src, tmp_path / "out", degenerate="fixed")
    assert counts["registered"] == 4
    reg = io.read_json(tmp_path / "out" / "registration.json")
    assert reg["mode"] == "fixed" and reg["motion"] is None   # forced: no analysis
    with pytest.raises(DshgsError, match="poses=known"):
        _run(src, tmp_path / "out2", poses="known")
    with pytest.raises(DshgsError, match="mapper"):
        _run(src, tmp_path / "out3", mapper="hierarchical")
