"""The mask refinement of the multi-view test (motion/multiview/refine.py): verdicts
applied to 03's masks."""
from __future__ import annotations

import numpy as np

from dshgs.motion.multiview.refine import apply_verdicts


def test_apply_verdicts_adds_dynamic_and_removes_static_regions_at_frame_size():
    ids = np.zeros((4, 6), np.uint32)
    ids[:, :2], ids[:, 2:4], ids[:, 4:] = 1, 2, 3
    first = np.zeros((8, 12), bool)
    first[:, 4:8] = True  # 03 called region 2 dynamic
    first[0, 0] = True    # and one stray pixel of region 1
    out = apply_verdicts([first], [ids], {1: "undecided", 2: "static", 3: "dynamic"})[0]
    expect = np.zeros((8, 12), bool)
    expect[:, 8:] = True  # region 3 added (ids upsampled x2, nearest)
    expect[0, 0] = True   # undecided: 03's pixel stays
    np.testing.assert_array_equal(out, expect)
