"""Sources other tools write: a nerfstudio dataset (transforms.json + images) and a COLMAP
project (images/ + sparse/0), detected by their contents, with their poses as known poses.
Round trip: our own export is both (DIR is a nerfstudio dataset, DIR/colmap a COLMAP
project) and reads back with the exported cameras exactly; a hand-made nerfstudio dataset
(OpenGL camera-to-world, OPENCV distortion, unsorted frames, images at another size than
w x h) reads back with the ground-truth cameras."""
import json
import shutil

import cv2
import numpy as np
import pytest

import export_world as W
from dshgs.errors import DshgsError
from dshgs.export import export
from dshgs.sources import detect_kind, ingest, open_source


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    p, store, scene = W.real_run(tmp_path_factory)
    return export(p, store, tmp_path_factory.mktemp("export-src") / "out", report=False, novel_views=False)


def _exported_poses(out):
    cams = json.loads((out / "cameras.json").read_text())
    return {f"{i:05d}": np.asarray(fr["world_to_camera"]) for i, fr in enumerate(cams["frames"])
            if fr["world_to_camera"] is not None}


@pytest.mark.parametrize("sub,kind", [("", "nerfstudio"), ("colmap", "colmap")])
def test_our_export_reads_back_as_a_source(out, tmp_path, sub, kind):
    root = out / sub if sub else out
    assert detect_kind(root) == kind
    src = open_source(root)
    t = json.loads((out / "transforms.json").read_text())
    assert src.kind == kind and src.num_frames == W.FRAMES == len(t["frames"])
    assert (src.width, src.height) == (t["w"], t["h"])
    np.testing.assert_allclose(src.K, [[t["fl_x"], 0, t["cx"]], [0, t["fl_y"], t["cy"]], [0, 0, 1]], atol=1e-9)
    assert getattr(src, "distortion", None) is None  # the export is undistorted
    poses = _exported_poses(out)
    assert list(src.frame_names) == sorted(poses)
    for name, T in zip(src.frame_names, src.world_to_camera):
        np.testing.assert_allclose(T, poses[name], atol=1e-9)
    img = cv2.imread(str(out / "colmap" / "images" / "00003.png"))[:, :, ::-1]
    assert np.array_equal(src.read_frame(3), img)
    info = ingest(src, tmp_path / "ingested", progress=False)
    cam = json.loads((tmp_path / "ingested" / "camera.json").read_text())
    assert info["K_source"] == "source" and len(cam["world_to_camera"]) == W.FRAMES  # known poses for 04


def test_a_nerfstudio_dataset_from_another_tool(tmp_path_factory, tmp_path):
    _, _, scene = W.real_run(tmp_path_factory)
    gt = json.loads((scene / "cameras.json").read_text())
    K = np.asarray(gt["K"], np.float64)
    (tmp_path / "images").mkdir()
    frames = []
    for i, fr in enumerate(gt["frames"]):
        img = cv2.imread(str(scene / fr["file"]))
        cv2.imwrite(str(tmp_path / "images" / f"frame_{i + 1}.jpg"),  # frame_10 after frame_9
                    cv2.resize(img, (2 * img.shape[1], 2 * img.shape[0])))  # files at 2x the declared w x h
        c2w = np.linalg.inv(np.asarray(fr["world_to_camera"])) @ np.diag([1.0, -1.0, -1.0, 1.0])
        frames.append({"file_path": f"images/frame_{i + 1}.jpg", "transform_matrix": c2w.tolist(),
                       "mask_path": "masks/unused.png"})
    frames.reverse()
    (tmp_path / "transforms.json").write_text(json.dumps({
        "camera_model": "OPENCV", "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
        "w": gt["width"], "h": gt["height"], "k1": 0.01, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}))
    src = open_source(tmp_path)
    assert src.kind == "nerfstudio" and src.frame_names == [f"frame_{i + 1}" for i in range(len(frames))]
    assert src.native_size == (2 * gt["width"], 2 * gt["height"])
    np.testing.assert_allclose(src.K, np.diag([2.0, 2.0, 1.0]) @ K, atol=1e-9)
    np.testing.assert_allclose(src.distortion, [0.01, 0, 0, 0, 0])
    for T, fr in zip(src.world_to_camera, gt["frames"]):
        np.testing.assert_allclose(T, fr["world_to_camera"], atol=1e-9)
    small = open_source(tmp_path, {"max_side": gt["width"]})  # resized back: K scales with it
    np.testing.assert_allclose(small.K, K, atol=1e-9)


def test_broken_sources_name_the_file(out, tmp_path):
    shutil.copytree(out / "colmap", tmp_path / "proj")
    (tmp_path / "proj" / "images" / "00002.png").unlink()
    with pytest.raises(DshgsError, match="00002.png"):
        open_source(tmp_path / "proj")
    d = json.loads((out / "transforms.json").read_text())
    (tmp_path / "ns").mkdir()
    d["camera_model"] = "OPENCV_FISHEYE"
    (tmp_path / "ns" / "transforms.json").write_text(json.dumps(d))
    with pytest.raises(DshgsError, match="transforms.json"):
        open_source(tmp_path / "ns")
