"""Issue 20, long videos: stage 04 maps a budget of frames spread evenly over the clip and
registers every other frame to the model afterwards (2D-3D absolute pose); a frame that
cannot be registered gets a pose interpolated in time; cameras.json says which.

End to end on the ray-cast room (exact ground-truth cameras): 6 of 20 frames mapped, the
14 others registered within 0.3 degree and 1 % of the trajectory of the truth after the Sim3
alignment `dshgs eval` uses; one frame with nothing static in it (its 03 mask covers the
whole image, so it has no feature) is interpolated and marked so.
"""
from __future__ import annotations

import numpy as np
import pytest

from dshgs import io
from dshgs.eval.pose import pose_errors
from dshgs.sfm.frame_select import mapping_pairs, registration_pairs, select_frames
from dshgs.sfm.register import complete_poses, interpolate_pose
from dshgs.stage import Context

from sfm_testscene import make_scene
from stage_module import stage_module

FRAMES, SIZE, BUDGET, BLIND = 20, (256, 144), 6, 10


def _rot_y(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _w2c(R: np.ndarray, centre) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.asarray(centre, float)
    return T


def test_selection_keeps_the_ends_and_spreads_the_budget_evenly():
    assert select_frames(40, 150) == list(range(40)) and select_frames(400, 0) == list(range(400))
    keep = select_frames(1800, 150)
    assert len(keep) == 150 and keep[0] == 0 and keep[-1] == 1799
    gaps = np.diff(keep)
    assert gaps.min() >= 12 and gaps.max() <= 13          # 1799 / 149 = 12.07
    assert select_frames(20, BUDGET) == [0, 4, 8, 11, 15, 19]


def test_matching_is_linear_in_the_frames():
    for n in (400, 1800, 7200):
        keep = select_frames(n, 150)
        mapped = mapping_pairs(keep, 10)
        more = registration_pairs(n, keep, 2)
        assert len(mapped) <= 150 * 2 * 10 and len(more) <= 4 * (n - 150)
        kept = set(keep)
        assert all(i in kept and j in kept for i, j in mapped)
        assert all((i in kept) != (j in kept) for i, j in more)  # never two left-out frames
        # every left-out frame is matched with its 2 nearest mapped frames on each side
        t = keep[70] + 1
        partners = sorted(j if i == t else i for i, j in more if t in (i, j))
        assert partners == [keep[69], keep[70], keep[71], keep[72]]


def test_interpolated_pose_is_slerp_and_linear_centre():
    Ta, Tb = _w2c(_rot_y(0.0), [0, 0, 0]), _w2c(_rot_y(40.0), [2.0, 0, 1.0])
    T = interpolate_pose(Ta, Tb, 0.25)
    np.testing.assert_allclose(T[:3, :3], _rot_y(10.0), atol=1e-12)
    np.testing.assert_allclose(-T[:3, :3].T @ T[:3, 3], [0.5, 0, 0.25], atol=1e-12)
    names = [f"{k:05d}.png" for k in range(5)]
    poses, src = complete_poses([None, Ta, None, Tb, None], {"00003.png"}, names)
    assert src == ["interpolated", "sfm", "interpolated", "registered", "interpolated"]
    np.testing.assert_allclose(poses[0], Ta)           # before the first real pose: copied
    np.testing.assert_allclose(poses[4], Tb)           # after the last
    np.testing.assert_allclose(poses[2][:3, :3], _rot_y(20.0), atol=1e-12)
    assert complete_poses([None, None], set(), names[:2]) == ([None, None], [None, None])


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    root = tmp_path_factory.mktemp("sfm_select")
    src, scene = make_scene(root, "orbit", frames=FRAMES, size=SIZE, seed=0, K_source="guess")
    m03 = root / "03_classify" / "masks"
    m03.mkdir(parents=True)
    for k in range(FRAMES):   # 03's masks: the moving box, and all of frame BLIND
        m = io.read_mask(scene / "masks" / f"{k:05d}.png")
        io.write_mask(m03 / f"{k:05d}.png", np.ones_like(m) if k == BLIND else m)
    stage = stage_module("04_sfm")
    params = {**stage.PARAMS, "max_sfm_frames": BUDGET, "max_num_features": 2048}
    counts = stage.run(Context(out=root / "04_sfm", inputs={"source": src, "03_classify": m03.parent},
                               params=params, show_progress=False))
    return {"out": root / "04_sfm", "scene": scene, "counts": counts}


def test_left_out_frames_get_registered_cameras_close_to_the_truth(room):
    out = room["out"]
    reg = io.read_json(out / "registration.json")
    sel = reg["selection"]
    assert sel["mapped"] == BUDGET and sel["left_out"] == FRAMES - BUDGET
    assert sel["mapped_frames"] == [0, 4, 8, 11, 15, 19] and "evenly spread" in sel["rule"]
    assert sel["pairs"]["left_out"] <= 4 * (FRAMES - BUDGET)
    cams = io.read_json(out / "cameras.json")["frames"]
    src = [f["pose_source"] for f in cams]
    assert all(f["world_to_camera"] is not None for f in cams)
    assert [s == "sfm" for s in src] == [k in sel["mapped_frames"] for k in range(FRAMES)]
    assert src[BLIND] == "interpolated" and src.count("interpolated") == 1
    assert src.count("registered") == FRAMES - BUDGET - 1
    assert reg["pose_sources"] == {"sfm": BUDGET, "registered": FRAMES - BUDGET - 1, "interpolated": 1}
    assert reg["post_registered"] == [f"frames/{k:05d}.png" for k in range(FRAMES)
                                      if src[k] == "registered"]
    assert room["counts"]["mapped"] == BUDGET and room["counts"]["interpolated"] == 1
    assert room["counts"]["registered"] == FRAMES - 1
    # the registered frames are in the model with their observations (export's colmap/)
    rec = io.read_colmap(out / "sparse")
    in_model = {im.name for im in rec.images.values() if im.has_pose}
    assert in_model == {f"{k:05d}.png" for k in range(FRAMES) if k != BLIND}
    assert all(len(im.get_observation_points2D()) > 50 for im in rec.images.values() if im.has_pose)

    gt = io.read_json(room["scene"] / "cameras.json")["frames"]
    err = pose_errors([f["world_to_camera"] for f in cams], [f["world_to_camera"] for f in gt])
    centres = np.array([-np.array(f["world_to_camera"])[:3, :3].T @ np.array(f["world_to_camera"])[:3, 3]
                        for f in gt])
    length = np.linalg.norm(np.diff(centres, axis=0), axis=1).sum()
    rot, cen = err["per_frame_rot_err_deg"], err["per_frame_centre_err"]
    registered = [k for k in range(FRAMES) if src[k] == "registered"]
    assert max(rot[k] for k in registered) < 0.3
    assert max(cen[k] for k in registered) < 0.01 * length
    # the interpolated frame sits between two real poses on a smooth orbit: close, not exact
    assert rot[BLIND] < 1.0 and cen[BLIND] < 0.02 * length
    assert err["rot_err_deg"] < 0.2 and err["ate_rel"] < 0.01
