"""06 trains and renders from 05's refined cameras (05_static/cameras.json), in the same
normalised frame 05 trained in: what 05 writes in world units comes back to the same
normalised world_to_camera, and 04's poses are used only without that file."""
import json

import numpy as np
import torch

from dshgs.dynamic.training_views import load_scene
from dshgs.static.run import write_refined_cameras
from dshgs.train.cameras import load_cameras, read_normalization
from dshgs.train.pose_opt import delta_matrix
from dynamic_testscene import make_inputs


def test_06_reads_the_poses_05_refined_in_its_normalised_frame(tmp_path):
    p = make_inputs(tmp_path, frames=4, size=(64, 36))
    sfm = p["04_sfm"]
    frames = sorted((p["source"] / "frames").glob("*.png"))
    norm = read_normalization(sfm / "normalization.json")
    posed = load_cameras(sfm / "cameras.json", norm, len(frames), interpolated=True)
    xi = torch.zeros(len(posed.frame_ids), 6)
    xi[2] = torch.tensor([0.01, -0.02, 0.005, 0.003, -0.002, 0.004])
    posed.viewmats = delta_matrix(xi) @ posed.viewmats
    report = {"enabled": True, "frames": {i: {"how": "trained"} for i in posed.frame_ids}}
    out = tmp_path / "refined.json"
    write_refined_cameras(sfm / "cameras.json", out, posed, norm, report)

    plain = load_scene(frames, None, sfm)
    refined = load_scene(frames, None, sfm, cameras_json=out)
    assert torch.allclose(refined.viewmats, posed.viewmats, atol=2e-6)     # the round trip through world units
    assert float((refined.viewmats[2] - plain.viewmats[2]).abs().max()) > 3e-3  # frame 2 really moved
    assert torch.allclose(refined.viewmats[[0, 1, 3]], plain.viewmats[[0, 1, 3]], atol=2e-6)
    d = json.loads(out.read_text())
    R = np.asarray(d["frames"][2]["world_to_camera"])[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)  # written as a rotation (COLMAP's quaternion round trip)
    assert d["frames"][2]["pose_refined"] == "trained" and d["frames"][2]["sfm_world_to_camera"] is not None
