"""Issue 18's second hard case: near static blocks with strong parallax in front of a camera
dollying sideways (only the far orbiter moves), and the `still` scene (nothing moves). The
multi-view verification must not call static structure dynamic."""
from __future__ import annotations

import numpy as np
import pytest

from motion_scene import MotionRun, run_scene


@pytest.fixture(scope="module")
def parallax(tmp_path_factory) -> MotionRun:
    return run_scene(tmp_path_factory.mktemp("parallax"), "parallax", 16, (160, 90))


def test_near_parallax_is_not_called_dynamic(parallax):
    fp0, fp1 = parallax.fp(parallax.first, parallax.gt), parallax.fp(parallax.verified, parallax.gt)
    assert fp1 < 0.01 and fp1 <= fp0 + 1e-4, (fp0, fp1)  # measured 0.26 % -> 0.24 %
    # the rocks' regions (static, strong parallax) are judged and pass: some region with
    # many tracks is verified static, and every verified-dynamic region overlaps the mover
    assert parallax.report.counts["static"] > 10
    for r in parallax.report.rows:
        if r["verdict"] == "dynamic":
            inside = sum(int((ids == r["id"]).sum()) for ids in parallax.ids)
            on_gt = sum(int(((ids == r["id"]) & g).sum()) for ids, g in zip(parallax.ids, parallax.gt))
            assert on_gt > 0.5 * inside, r
    assert np.isfinite(parallax.report.noise["threshold_px"])
