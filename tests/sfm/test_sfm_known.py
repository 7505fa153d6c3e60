"""Stage 04 with the source's own cameras (poses=known): poses kept exactly, points
triangulated where the ground-truth depth says the surface is; poses=estimate reports
its error against them."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dshgs import io, synth
from dshgs.stage import Context

from sfm_testscene import make_source  # noqa: E402
from stage_module import stage_module

FRAMES = 12


def _stage():
    return stage_module("04_sfm")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("sfm_known")
    scene = synth.generate("courtyard", root / "scene", frames=FRAMES, size=(256, 144), seed=2, progress=False)
    src = make_source(scene, root / "source", K_source="source", poses=True)
    m03 = root / "03_classify"
    m03.mkdir()
    (m03 / "masks").symlink_to(scene / "masks", target_is_directory=True)
    return root, scene, src, m03


def _run(scene, name, **params):
    root, _, src, m03 = scene
    stage = _stage()
    ctx = Context(out=root / name, inputs={"source": src, "03_classify": m03},
                  params={**stage.PARAMS, **params}, show_progress=False)
    return stage.run(ctx), root / name


def test_known_poses_are_kept_and_points_sit_on_the_true_surfaces(scene):
    counts, out = _run(scene, "known")
    gt = io.read_json(scene[1] / "cameras.json")
    cams = io.read_json(out / "cameras.json")
    for a, b in zip(cams["frames"], gt["frames"]):
        np.testing.assert_allclose(a["world_to_camera"], b["world_to_camera"], atol=1e-12)
    np.testing.assert_allclose(cams["K"], gt["K"], atol=1e-12)       # a known K stays fixed
    reg = io.read_json(out / "registration.json")
    assert reg["mode"] == "known" and reg["registered"] == FRAMES and reg["motion"] is None
    assert reg["reprojection_error_px"]["mean"] < 1.0 and counts["points"] > 200
    # Each point's depth in each observing camera against the renderer's z-depth there.
    rec = io.read_colmap(out / "sparse")
    depth = {p.stem: np.load(p) for p in (scene[1] / "depth").glob("*.npy")}
    rel = []
    for p in rec.points3D.values():
        for el in p.track.elements:
            im = rec.images[el.image_id]
            T = np.asarray(gt["frames"][int(Path(im.name).stem)]["world_to_camera"])
            z = (T[:3, :3] @ p.xyz + T[:3, 3])[2]
            c, r = np.floor(im.points2D[el.point2D_idx].xy).astype(int)
            rel.append(abs(z - depth[Path(im.name).stem][r, c]) / depth[Path(im.name).stem][r, c])
    rel = np.array(rel)
    assert np.median(rel) < 0.01 and np.percentile(rel, 90) < 0.05


@pytest.mark.parametrize("mapper", ["incremental", "global"])
def test_estimated_poses_are_reported_against_the_source_poses(scene, mapper):
    counts, out = _run(scene, f"estimate_{mapper}", poses="estimate", mapper=mapper)
    reg = io.read_json(out / "registration.json")
    assert reg["mode"] == mapper and counts["registered"] == FRAMES
    against = reg["against_source_poses"]
    assert against["registered"] == FRAMES and against["rot_err_deg"] < 1.0 and against["ate_rel"] < 0.02
    assert "per_frame_rot_err_deg" not in against
