"""Issue 18's third hard case: `dshgs synth street`, a wide lens (focal 0.67 x the width)
driving forward, a car ahead driving away in the camera's lane and an oncoming car. Under
forward motion every image point moves along its epipolar line through the epipole (the
image centre; the camera turns by +-2.7 deg with its path, which hardly changes that), so the
paper's two-view test sees neither car; the multi-view verification
(exact cameras and static depth, motion_scene.py) must find them."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dshgs.synth import build_scene
from motion_scene import MotionRun, run_scene


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> MotionRun:
    return run_scene(tmp_path_factory.mktemp("street"), "street", 24, (320, 180))


@pytest.fixture(scope="module")
def run_objects(tmp_path_factory) -> MotionRun:
    """The same clip with the scene's own object ids as the instances (what SAM2 would give)."""
    return run_scene(tmp_path_factory.mktemp("street_objects"), "street", 24, (320, 180), instances="objects")


def test_street_scene_is_a_wide_lens_driving_forward_with_two_cars():
    spec = build_scene("street", frames=5, size=(320, 180))
    assert spec.K[0, 0] == pytest.approx(0.67 * 320, rel=1e-9)
    centres = np.stack([-T[:3, :3].T @ T[:3, 3] for T in spec.world_to_camera])
    step = np.diff(centres, axis=0)
    assert np.all(step[:, 1] > 2.0) and np.all(np.abs(step[:, 2]) < 1e-9)   # forward along y
    ahead, oncoming = (m for m in spec.movers if m.moving)
    gap = ahead.poses[:, 1, 3] - centres[:, 1]
    assert gap[0] == pytest.approx(6.0) and gap[-1] == pytest.approx(10.0)   # drives away
    assert np.all(np.diff(oncoming.poses[:, 1, 3]) < 0)                       # comes towards us


def test_two_view_pass_sees_neither_car(run):
    assert run.J(run.first, run.gt) < 0.1  # measured 0.000 (24 frames 320x180)


def test_verification_finds_the_car_ahead_without_flooding_the_frame(run):
    J0, J1 = run.J(run.first, run.gt), run.J(run.verified, run.gt)
    assert J1 > J0 + 0.3, (J0, J1)                # measured 0.000 -> 0.579 (the turning street, the pipeline's 03 params)
    assert run.fp(run.verified, run.gt) < 0.04    # measured 1.45 % of the frame
    assert run.report.counts["dynamic"] >= 1


def test_with_whole_object_instances_both_cars_are_found(run_objects):
    """03 and 04 apart from stage 01: given one instance per object, the car ahead fails depth
    order and the oncoming car fails contact (its lower edge, carried down from its tracks,
    reads (1 - k) x 1.3 m over the road, k = v_cam / (v_cam + v_car)); nothing static does."""
    r = run_objects
    assert r.J(r.verified, r.gt) >= 0.8            # measured 0.975 (24 frames 320x180)
    assert r.fp(r.verified, r.gt) < 0.005          # measured 0.39 % of the frame
    rows = {row["id"]: row for row in r.report.rows}
    decided = sorted(row["decided_by"] for row in rows.values() if row["verdict"] == "dynamic")
    assert decided == ["contact", "depth_order"], decided


@pytest.mark.xfail(strict=True, reason="issue 18 asks J >= 0.8 for the street scene's cars: with stage 01's "
                   "classical instances J is 0.579 (0.975 with one instance per object, the test above): the "
                   "oncoming car, dark and plain, has 44 tracks, cut into three ids that cover road and walls "
                   "in other frames; choosing every (instance, frame) by the ground truth would reach 0.82")
def test_street_cars_reach_the_issues_target(run):
    assert run.J(run.verified, run.gt) >= 0.8
