"""motion/rigidity.py + motion/object_sfm.py: one SE(3) per frame for a rigid mover, judged
against the static tracks' noise, scaled by its ground contact.

The reference is the synth `rigidbox` scene's exact ground truth: its cart's object_to_world
per frame (scenes.py), its blob an articulated, deforming object. Matches are exact surface
points (synth/matches.py), chained into tracks by stage 04's own chaining (the chaining
adds its sub-pixel hops), so the fit sees what it sees in the pipeline, less the matcher.
"""
from __future__ import annotations

import numpy as np
import pytest

from dshgs.geometry.epipolar import rotation_error_deg
from dshgs.motion.multiview.tracks import chain_tracks
from dshgs.motion.object_sfm import ObjectFit
from dshgs.motion.rigidity import fit_rigid, ground_scale, static_noise
from dshgs.synth import build_scene
from dshgs.synth.matches import exact_pairs, mover_ids

GROUND = (np.array([0.0, 0.0, 1.0]), 0.0)  # the synth ground z = 0


def _fit_scene(noise_px: float = 0.0):
    spec = build_scene("rigidbox", frames=24, size=(320, 180))
    pairs, ids = exact_pairs(spec, per_box=600, ground=600, noise_px=noise_px, seed=0)
    tracks = chain_tracks(pairs, ids, (spec.width, spec.height), max_len=5, per_start=1500)
    movers = set(mover_ids(spec))
    static = ~np.isin(tracks.region, list(movers))
    noise = static_noise(tracks.xy[static], tracks.frame[static], spec.world_to_camera, spec.K)
    out = {}
    for name, oid in (("cart", mover_ids(spec)[0]), ("blob", mover_ids(spec)[1])):
        sel = tracks.region == oid
        out[name] = fit_rigid(oid, tracks.xy[sel], tracks.frame[sel], spec.K, spec.world_to_camera,
                              GROUND, noise)
    return spec, noise, out


@pytest.fixture(scope="module")
def rigidbox():
    return _fit_scene()


@pytest.fixture(scope="module")
def rigidbox_noisy():
    """Matches with 0.1 px Gaussian jitter per coordinate (bench/eval_rigid.py's middle case)."""
    return _fit_scene(0.1)


def _pose_errors(spec, P):
    """(rotation since frame 0 per frame (deg), the GT box centre carried by the fitted
    poses: error per frame / the path length)."""
    gt = spec.movers[0].poses
    rot = [rotation_error_deg(P[f][:3, :3] @ P[0][:3, :3].T, gt[f][:3, :3] @ gt[0][:3, :3].T)
           for f in range(spec.frames)]
    centre0 = np.linalg.inv(P[0]) @ gt[0][:, 3]
    track = np.stack([P[f] @ centre0 for f in range(spec.frames)])[:, :3]
    path = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    return np.asarray(rot), np.linalg.norm(track - gt[:, :3, 3], axis=1) / path


def test_cart_is_rigid_with_its_pose_track(rigidbox):
    spec, noise, res = rigidbox
    cart = res["cart"]
    assert cart.verdict == "rigid", cart.why
    assert cart.fitted_frames == list(range(spec.frames))
    gt = spec.movers[0].poses
    P = cart.object_to_world
    # rotation: the motion since frame 0 (the object frame itself is the fit's choice)
    rot = [rotation_error_deg(P[f][:3, :3] @ P[0][:3, :3].T, gt[f][:3, :3] @ gt[0][:3, :3].T)
           for f in range(spec.frames)]
    assert max(rot) < 1.0
    # translation: the GT box centre carried by the fitted poses (the scale included)
    centre0 = np.linalg.inv(P[0]) @ gt[0][:, 3]
    track = np.stack([P[f] @ centre0 for f in range(spec.frames)])[:, :3]
    path = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    err = np.linalg.norm(track - gt[:, :3, 3], axis=1)
    # planar on the ground (measured 0.83 % worst, 0.43 % mean; the 6-dof fit alone: 1.06 %):
    # what is left is the contact's bias, the lowest tracked point a few cm above the base
    assert cart.model == "planar", cart.bic
    assert err.max() < 0.01 * path
    assert err.mean() < 0.006 * path


def test_noisy_matches_cart_planar_within_one_percent(rigidbox_noisy):
    """0.1 px jitter: the 6-dof fit alone was 1.37 % of the path off at its worst frame
    (2.0 deg); on the ground the planar motion (3 dof per frame) is kept by the BIC and
    brings the translation under the issue's 1 %."""
    spec, noise, res = rigidbox_noisy
    cart = res["cart"]
    assert 0.08 < noise < 0.15
    assert cart.verdict == "rigid", cart.why
    assert cart.model == "planar" and cart.bic["planar"] < cart.bic["6-dof"]
    rot, err = _pose_errors(spec, cart.object_to_world)
    assert err.max() < 0.01  # measured 0.58 %
    # the yaw drifts along the sequence (measured 2.5 deg at the last frame): each chained
    # track spans 5 frames at most, so the yaw is handed from track to track, a random walk
    # that the planar model does not anchor. Not yet the 1 deg.
    assert rot.max() < 3.0
    # a planar pose turns about the ground's normal only
    for f in range(spec.frames):
        assert abs(cart.object_to_world[f][2, 2] - 1.0) < 1e-9


def test_noisy_matches_blob_is_not_rigid(rigidbox_noisy):
    _, _, res = rigidbox_noisy
    assert res["blob"].verdict == "non-rigid", res["blob"].why
    assert res["blob"].ratio > 2.0


def test_cart_points_rest_on_the_ground(rigidbox):
    """The scale's premise, checked in the world: at every frame the lowest object point is
    at the ground and the cart's points stay inside its GT box."""
    spec, _, res = rigidbox
    cart = res["cart"]
    half = spec.movers[0].half
    for f in range(0, spec.frames, 5):
        T = cart.object_to_world[f]
        W = cart.points @ T[:3, :3].T + T[:3, 3]
        assert abs(W[:, 2].min()) < 0.005  # the scale is the median over frames: mm apart
        local = (W - spec.movers[0].poses[f][:3, 3]) @ spec.movers[0].poses[f][:3, :3]
        # a few chained tracks hop at the box edges (up to 6 cm out); the bulk sits on the box
        assert np.quantile((np.abs(local) - half).max(1), 0.95) < 0.02


def test_blob_is_not_rigid(rigidbox):
    _, noise, res = rigidbox
    blob = res["blob"]
    assert blob.verdict == "non-rigid", blob.why
    assert blob.object_to_world is None
    assert blob.ratio > 2.0


def test_noise_of_exact_static_tracks_is_tiny(rigidbox):
    """Exact matches: the static yardstick is float32 rounding, far below a pixel."""
    _, noise, _ = rigidbox
    assert 0 <= noise < 1e-3


def test_ground_scale_is_exact_for_a_point_on_the_ground():
    """Analytic: a unit-scale object whose lowest point, at true scale 2.5, sits on z = 0."""
    s_true = 2.5
    X = np.array([[0.0, 0.0, 0.0], [0.3, -0.1, 0.2], [-0.2, -0.4, 0.5]])  # camera axes: -y is up
    C = np.eye(4)  # camera at (0, 0, 1.6) looking along +y, OpenCV axes (x right, y down)
    C[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    C[:3, 3] = -C[:3, :3] @ np.array([0.0, 0.0, 1.6])
    # object_to_camera at unit scale: the object's base point at world (0, 8, 0)
    M = np.eye(4)
    M[:3, 3] = (C[:3, :3] @ np.array([0.0, 8.0, 0.0]) + C[:3, 3]) / s_true
    fit = ObjectFit(poses={0: M}, points=X.copy())
    # the base point is the lowest only if the others are above it in the world
    assert ground_scale(fit, C[None], *GROUND) == pytest.approx(s_true, rel=1e-12)


def test_undecided_without_a_ground_or_tracks(rigidbox):
    spec, noise, res = rigidbox
    r = fit_rigid(7, np.zeros((3, 5, 2)), np.full((3, 5), -1), spec.K, spec.world_to_camera, GROUND, noise)
    assert r.verdict == "undecided" and "too few" in r.why


def test_every_other_frame_fitted_covers_the_clip_at_the_tracks_step():
    """Pairs at t and t + 2: tracks hold every other frame, one fit poses the odd frames only
    (DAVIS car-shadow: 19 of 40); the even ones between two fits are covered (interpolated)."""
    from dshgs.motion.rigidity import covered_frames, track_step

    frame = np.array([[1, 3, 5, -1], [2, 4, 6, 8], [7, 9, -1, -1]])
    assert track_step(frame) == 2
    assert track_step(np.array([[0, 1, 2], [4, 5, -1]])) == 1
    seen, fitted = list(range(40)), list(range(1, 38, 2))
    assert covered_frames(seen, fitted, 2) == list(range(1, 38))  # 0, 38, 39 lie outside the fits
    assert covered_frames(seen, fitted, 1) == list(range(1, 38))
    assert covered_frames(seen, [1, 9], 2) == [1, 2, 3, 7, 8, 9]  # a gap of 8 frames is not covered
    assert covered_frames(seen, [], 2) == []
