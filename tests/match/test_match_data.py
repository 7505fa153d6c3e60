"""Matches on real data with ground truth (KITTI poses), on wide-baseline pairs, and on a
synthetic scene with exact depth and poses. Skipped with a reason when data is absent."""
import json

import numpy as np
import pytest

from conftest import data_path
from dshgs import io
from dshgs.geometry import epipolar as ep
from dshgs.match import make_matcher
from dshgs.match.accuracy import (kitti_K, kitti_world_to_camera, points_in_mask, pose_errors,
                                  reproject)

pytestmark = pytest.mark.data


@pytest.fixture(scope="module")
def kitti():
    d = data_path("kitti06")
    poses = np.loadtxt(d / "06.txt")
    images = {k: io.read_image(d / f"kitti06-{k}-color.png") for k in (12, 13, 14, 17)}
    return poses, images


@pytest.mark.parametrize("backend", ["dense", "sift"])
@pytest.mark.parametrize("pair", [(12, 13), (13, 14), (14, 17)])
def test_kitti_relative_pose(kitti, backend, pair):
    """Essential matrix (MAGSAC, 1 px) from the matches against KITTI's ground truth.

    KITTI's cx, cy are in pixel-index units; kitti_K adds 0.5 (COLMAP convention). The
    camera turns only ~0.1 degree between these frames, so the 0.5 degree rotation bound
    alone is weak; the translation direction (5 degrees) is the real test."""
    poses, images = kitti
    a, b = pair
    res = make_matcher(backend).match(images[a], images[b])
    err = pose_errors(res.ptsA, res.ptsB, kitti_K(), kitti_world_to_camera(poses[a]),
                      kitti_world_to_camera(poses[b]), threshold_px=1.0)
    assert err["inliers"] >= 200
    assert err["inlier_ratio"] > 0.8
    assert err["rot_err_deg"] < 0.5
    assert err["t_err_deg"] < 5.0


def test_kitti_matches_agree_with_the_true_epipolar_geometry(kitti):
    poses, images = kitti
    K = kitti_K()
    res = make_matcher("dense").match(images[12], images[14])
    R, t = ep.relative_motion(kitti_world_to_camera(poses[12]), kitti_world_to_camera(poses[14]))
    d = ep.sampson_distance(ep.fundamental_from_essential(ep.essential_from_pose(R, t), K),
                            res.ptsA, res.ptsB)
    assert np.median(d) < 0.4 and (d < 3).mean() > 0.95


def test_wide_baseline_pair_sift():
    """sacre_coeur (a strong viewpoint change) is within SIFT's reach; toronto (about 10x
    scale change) is not, for any classical backend: bench/bench_match.py reports it."""
    d = data_path("pairs")
    A, B = io.read_image(d / "sacre_coeur_A.jpg"), io.read_image(d / "sacre_coeur_B.jpg")
    res = make_matcher("sift").match(A, B)
    F, inl = ep.estimate_fundamental(res.ptsA, res.ptsB, threshold_px=2.0)
    assert inl.sum() >= 50 and inl.mean() > 0.5   # measured 76 of 120


def test_synth_static_matches_reproject_under_one_pixel(tmp_path):
    from dshgs import synth
    out = synth.generate("courtyard", tmp_path / "court", frames=12, size=(192, 108), seed=0,
                         progress=False)
    cams = json.loads((out / "cameras.json").read_text())
    K = np.asarray(cams["K"])
    T = [np.asarray(f["world_to_camera"]) for f in cams["frames"]]
    m = make_matcher("dense", num_matches=3000)
    errs = []
    # 12 frames sample the 40-frame path coarsely: one step here is ~3.5 steps there
    for i, j in [(0, 1), (4, 5), (8, 9)]:
        A, B = io.read_image(out / "frames" / f"{i:05d}.png"), io.read_image(out / "frames" / f"{j:05d}.png")
        res = m.match(A, B, seed=i)
        true_b, valid = reproject(res.ptsA, np.load(out / "depth" / f"{i:05d}.npy"), K, T[i], T[j])
        static = ~points_in_mask(res.ptsA, io.read_mask(out / "masks" / f"{i:05d}.png")) \
            & ~points_in_mask(res.ptsB, io.read_mask(out / "masks" / f"{j:05d}.png"))
        keep = valid & static
        assert keep.mean() > 0.8
        errs.append(np.linalg.norm(true_b[keep] - res.ptsB[keep], axis=1))
    e = np.concatenate(errs)
    assert np.median(e) < 1.0      # measured 0.22 px
    assert (e > 3).mean() < 0.05   # outliers; measured 0.3-1.3% per pair
