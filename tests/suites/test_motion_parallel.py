"""Issue 18's first hard case: a box sliding exactly along the camera's travel (its motion lies
in every pair's epipolar planes). Stage 03's two-view test misses it; the multi-view
verification (exact cameras and static depth, motion_scene.py) finds it by depth order: its
static interpretation (twice as far, k = 2) sinks under the ground it hides."""
from __future__ import annotations

import pytest

from motion_scene import MotionRun, run_scene


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> MotionRun:
    return run_scene(tmp_path_factory.mktemp("parallel"), "parallel", 16, (160, 90))


def test_two_view_pass_misses_the_parallel_box(run):
    # measured 0.19: only the orbiter (the second mover) is found
    assert run.J(run.first, run.gt) < 0.35


def test_verification_finds_it_by_depth_order(run):
    J0, J1 = run.J(run.first, run.gt), run.J(run.verified, run.gt)
    assert J1 > J0 + 0.3 and J1 > 0.5, (J0, J1)  # measured 0.19 -> 0.56 (16 frames 160x90)
    by = {r["decided_by"] for r in run.report.rows
          if r["verdict"] == "dynamic" and r["first_pass_dynamic_frac"] < 0.5}
    assert "depth_order" in by
    # little static is added: the box's stage-01 instance spills a little over its shadow at
    # this size (measured 0.77 % -> 1.13 % of the frame)
    assert run.fp(run.verified, run.gt) < 0.015
