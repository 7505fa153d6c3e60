"""motion/multiview/rigid_movers.py + sfm/verified.fit_movers: stage 04's rigid.json, built
from the verification's tracks, the kept poses and the ground plane of the kept model.

The reference is the synth `rigidbox` scene (exact matches, synth/matches.py, chained by 04's
own chaining): its cart a rigid mover with exact poses per frame, its blob a deforming one.
The model is a pycolmap Reconstruction holding the scene's camera and points on its ground
and back wall, so the ground plane comes from fit_movers' own fit, not from the test. One
rigidity fit of the cart per file (~25 s on one core): the module fixture.
"""
from __future__ import annotations

import logging
from types import SimpleNamespace

import numpy as np
import pytest

import dshgs  # noqa: F401  (before pycolmap)
from dshgs import artifacts
from dshgs.geometry.epipolar import rotation_error_deg
from dshgs.motion.multiview.rigid_movers import (FORMAT, empty, finally_dynamic, pinhole_tracks,
                                                 rigid_objects, write_rigid)
from dshgs.motion.multiview.tracks import Tracks, chain_tracks
from dshgs.sfm.config import SfmConfig
from dshgs.sfm.verified import fit_movers
from dshgs.synth import build_scene
from dshgs.synth.matches import exact_pairs, mover_ids

FRAMES = 24
LOG = logging.getLogger("test")


def _model(spec):
    """A pycolmap Reconstruction with the scene's pinhole camera and 600 points on its ground
    (z = 0) and 400 on its back wall (y = 14): the kept model's points."""
    import pycolmap

    K = spec.K
    rec = pycolmap.Reconstruction()
    rec.add_camera(pycolmap.Camera(model="PINHOLE", width=spec.width, height=spec.height, camera_id=1,
                                   params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]))
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-8, 8, 600), rng.uniform(-16, 14, 600), np.zeros(600)]
    wall = np.c_[rng.uniform(-8, 8, 400), np.full(400, 14.0), rng.uniform(0, 4, 400)]
    for X in np.r_[ground, wall]:
        rec.add_point3D(X, pycolmap.Track(), np.zeros(3, np.uint8))
    return rec


@pytest.fixture(scope="module")
def rigidbox():
    spec = build_scene("rigidbox", frames=FRAMES, size=(320, 180))
    pairs, ids = exact_pairs(spec, per_box=600, ground=600, noise_px=0.0, seed=0)
    tracks = chain_tracks(pairs, ids, (spec.width, spec.height), max_len=5, per_start=1500)
    cart, blob = mover_ids(spec)[:2]
    # verify.json's rows as 04 would leave them: the cart verified dynamic, the blob left
    # undecided over 03's dynamic first pass (dynamic in the final masks), the ground static
    rows = [{"id": 1, "verdict": "static", "first_pass_dynamic_frac": 0.0},
            {"id": cart, "verdict": "dynamic", "first_pass_dynamic_frac": 0.0},
            {"id": blob, "verdict": "undecided", "first_pass_dynamic_frac": 0.9}]
    final = SimpleNamespace(mode="incremental", reconstruction=_model(spec),
                            world_to_camera=list(spec.world_to_camera))
    rep = SimpleNamespace(tracks=tracks, rows=rows)
    content = fit_movers(final, rep, SfmConfig(), LOG)
    return spec, content, {o["object_id"]: o for o in content["objects"]}, (cart, blob), (final, rep)


def _pose_errors(P: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """(worst rotation since frame 0 (deg), worst GT box centre carried by the poses / the
    path length): bench/eval_rigid.py's pose_errors."""
    rot = [rotation_error_deg(P[f][:3, :3] @ P[0][:3, :3].T, gt[f][:3, :3] @ gt[0][:3, :3].T)
           for f in range(len(gt))]
    c0 = np.linalg.inv(P[0]) @ gt[0][:, 3]
    track = np.stack([P[f] @ c0 for f in range(len(gt))])[:, :3]
    path = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    return max(rot), float(np.linalg.norm(track - gt[:, :3, 3], axis=1).max() / path)


def test_the_cart_is_rigid_with_its_pose_per_frame(rigidbox):
    spec, content, objs, (cart, blob), _ = rigidbox
    assert content["format"] == FORMAT and content["frame"] == "model" and content["n_frames"] == FRAMES
    # the plane fit_movers fitted to the model's points is the synth ground z = 0, tilted by
    # the wall's foot among its inliers (within 1 % of the scene's size: measured 0.06 deg)
    n, d = np.array(content["ground"]["normal"]), content["ground"]["offset"]
    assert np.degrees(np.arccos(min(n[2], 1.0))) < 0.2 and abs(d) < 0.02
    assert content["noise_px"] < 1e-3  # exact matches: the chaining's sub-pixel hops only
    assert sorted(objs) == [cart, blob]
    o = objs[cart]
    assert o["verdict"] == "rigid", o["why"]
    assert o["model"] == "planar" and o["ratio"] < 2 and o["tracks"] > 400
    assert o["frames"] == list(range(FRAMES))
    P = np.array(o["object_to_world"])
    assert P.shape == (FRAMES, 4, 4)
    rot, trans = _pose_errors(P, spec.movers[0].poses)
    # measured 0.25 deg and 0.83 % of the 4.6 m path (bench/results/rigid.md, exact matches)
    assert rot < 1.0 and trans < 0.01
    # the points, in object coordinates, put into the world at frame 0: the cart's lowest
    # point rests on the ground (the contact that fixed the scale), its centroid at the origin
    X = np.array(o["points"])
    assert 50 <= len(X) <= 4000
    assert np.abs(X.mean(0)).max() < 1e-4
    Xw = X @ P[0][:3, :3].T + P[0][:3, 3]
    assert abs(Xw[:, 2].min()) < 0.02


def test_the_blob_is_non_rigid_without_a_pose(rigidbox):
    _, _, objs, (_, blob), _ = rigidbox
    o = objs[blob]
    assert o["verdict"] == "non-rigid", o["why"]
    assert o["ratio"] > 2.0
    assert o["object_to_world"] is None and o["points"] is None


def test_rigid_json_round_trips(rigidbox, tmp_path):
    _, content, objs, (cart, blob), _ = rigidbox
    write_rigid(tmp_path / "rigid.json", content)
    back = artifacts.read_rigid(tmp_path)
    assert back["format"] == 1 and back["n_frames"] == FRAMES
    assert [o["object_id"] for o in back["objects"]] == [o["object_id"] for o in content["objects"]]
    got = {o["object_id"]: o for o in back["objects"]}
    assert len(got[cart]["object_to_world"]) == FRAMES
    assert np.allclose(np.stack(got[cart]["object_to_world"]), objs[cart]["object_to_world"], atol=1e-9)
    assert got[cart]["points"].shape == (len(objs[cart]["points"]), 3)
    assert got[blob]["object_to_world"] is None
    rows = artifacts.describe_rigid(tmp_path)
    assert [(r["object_id"], r["verdict"], r["frames"]) for r in rows] == [
        (cart, "rigid", FRAMES), (blob, "non-rigid", len(objs[blob]["frames"]))]


def test_off_or_nothing_dynamic_gives_no_objects(rigidbox, tmp_path):
    spec, _, _, _, (final, rep) = rigidbox
    assert fit_movers(final, rep, SfmConfig(rigid_fit=False), LOG) is None
    turning = SimpleNamespace(**{**vars(final), "mode": "rotation"})
    assert fit_movers(turning, rep, SfmConfig(), LOG) is None
    none = rigid_objects(rep.tracks, [], final.world_to_camera, spec.K, None)
    assert none["objects"] == [] and none["noise_px"] is None and none["n_frames"] == FRAMES
    # what 04 writes then: the empty content, read back
    write_rigid(tmp_path / "rigid.json", empty(FRAMES))
    back = artifacts.read_rigid(tmp_path)
    assert back["objects"] == [] and back["n_frames"] == FRAMES and back["ground"] is None


def test_finally_dynamic_is_what_the_final_masks_hold():
    rows = [{"id": 3, "verdict": "dynamic", "first_pass_dynamic_frac": 0.0},
            {"id": 1, "verdict": "undecided", "first_pass_dynamic_frac": 0.6},
            {"id": 2, "verdict": "undecided", "first_pass_dynamic_frac": 0.4},
            {"id": 4, "verdict": "static", "first_pass_dynamic_frac": 1.0}]
    assert finally_dynamic(rows) == [1, 3]


def test_pinhole_tracks_undo_the_lens():
    import pycolmap

    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=320, height=180, params=[300.0, 160.0, 90.0, 0.2])
    n = np.array([[0.3, -0.2], [-0.4, 0.25], [0.0, 0.0]])
    xy = np.full((3, 2, 2), np.nan)
    xy[:, 0] = np.asarray(cam.img_from_cam(np.c_[n, np.ones(3)]), np.float64)
    frame = np.array([[0, -1]] * 3)
    out, K = pinhole_tracks(Tracks(xy, frame, np.array([5, 5, 5])), cam)
    assert np.allclose(K, [[300, 0, 160], [0, 300, 90], [0, 0, 1]])
    # the distorted pixels (0.2 radial: up to 5 px off at these points) back on the pinhole ones
    assert np.abs(xy[:2, 0] - (n[:2] * 300 + [160, 90])).max() > 3
    assert np.allclose(out.xy[:, 0], n * 300 + [160, 90], atol=1e-6)
    assert np.isnan(out.xy[:, 1]).all()
