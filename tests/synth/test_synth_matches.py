"""synth/matches.py: exact matches in stage 02's pair format, checked against the cameras'
own epipolar geometry (independent of how the points were drawn) and the instance maps."""
from __future__ import annotations

import numpy as np

from dshgs.geometry.epipolar import essential_from_pose, fundamental_from_essential, relative_motion, sampson_distance
from dshgs.synth import build_scene
from dshgs.synth.matches import GROUND_ID, exact_pairs, mover_ids


def test_ground_matches_obey_the_camera_motion_and_parts_merge():
    spec = build_scene("rigidbox", frames=3, size=(160, 90))
    pairs, ids = exact_pairs(spec, per_box=300, ground=400)
    assert [(p["i"], p["j"]) for p in pairs] == [(0, 1), (1, 2)]
    # the blob's head is a part of the blob: one instance id for both
    assert mover_ids(spec)[1] == mover_ids(spec)[2] != mover_ids(spec)[0]
    assert not np.isin(ids[0], [mover_ids(spec)[1] + 1]).any()
    for p in pairs:
        a = p["ptsA"].astype(np.float64)
        on_ground = ids[p["i"]][a[:, 1].astype(int), a[:, 0].astype(int)] == GROUND_ID
        assert on_ground.sum() > 50
        R, t = relative_motion(spec.world_to_camera[p["i"]], spec.world_to_camera[p["j"]])
        F = fundamental_from_essential(essential_from_pose(R, t), spec.K)
        d = sampson_distance(F, a[on_ground], p["ptsB"].astype(np.float64)[on_ground])
        assert d.max() < 1e-3  # float32 pixel coordinates
        # the cart's matches move with the cart, not the camera: most break the static geometry
        cart = ids[p["i"]][a[:, 1].astype(int), a[:, 0].astype(int)] == mover_ids(spec)[0]
        assert cart.sum() > 20
        assert np.median(sampson_distance(F, a[cart], p["ptsB"].astype(np.float64)[cart])) > 0.2
