"""Stage 04 on real images: instant-ngp's fox (50 photos) ingested at max_side 480, against
the poses of its transforms.json (camera-to-world, OpenGL axes)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dshgs import io
from dshgs.eval.pose import pose_errors
from dshgs.sources import ingest, open_source
from dshgs.stage import Context

from conftest import data_path
from stage_module import stage_module

# OpenGL camera axes (x right, y up, z back) -> OpenCV (x right, y down, z forward)
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def fox_world_to_camera(fox: Path, frame_names: list[str]) -> list[np.ndarray]:
    """Ground-truth world_to_camera [4,4] (OpenCV) per ingested frame, from transforms.json."""
    tj = io.read_json(fox / "transforms.json")
    c2w = {Path(f["file_path"]).stem: np.asarray(f["transform_matrix"], np.float64) for f in tj["frames"]}
    return [np.linalg.inv(c2w[name] @ GL_TO_CV) for name in frame_names]


@pytest.mark.data
@pytest.mark.slow
def test_fox_registers_45_of_50_with_median_rotation_error_under_2_degrees(tmp_path):
    fox = data_path("fox")
    src = tmp_path / "source"
    ingest(open_source(fox / "images", {"max_side": 480}), src, progress=False)
    cam = io.read_json(src / "camera.json")
    assert cam["K_source"] == "guess" and max(cam["width"], cam["height"]) == 480
    stage = stage_module("04_sfm")
    counts = stage.run(Context(out=tmp_path / "out", inputs={"source": src}, params=dict(stage.PARAMS),
                               show_progress=False))
    assert counts["frames"] == 50 and counts["registered"] >= 45
    est = [f["world_to_camera"] for f in io.read_json(tmp_path / "out" / "cameras.json")["frames"]]
    err = pose_errors(est, fox_world_to_camera(fox, cam["frame_names"]))
    assert err["registered"] >= 45
    assert err["rot_err_deg_median"] < 2.0
    assert err["ate_rel"] < 0.01
