"""lib/dshgs/sources: every source kind round-trips; cameras converted exactly; clear errors."""
from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from dshgs import io
from dshgs.errors import DshgsError
from dshgs.sources import (SourceOptions, detect_kind, ingest, load_ground_truth,
                           open_source)

DATA = Path(os.environ.get("DSHGS_DATA", Path(__file__).resolve().parents[3] / "shared" / "data"))


def _images(n, h, w, seed):
    """Random noise images (for lossless PNG round trips)."""
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def _smooth_images(n, h, w, seed):
    """Random but smooth images: JPEG keeps them within a few levels."""
    rng = np.random.default_rng(seed)
    return [cv2.resize(rng.integers(30, 226, (3, 4, 3)).astype(np.float32), (w, h),
                       interpolation=cv2.INTER_LINEAR).round().astype(np.uint8)
            for _ in range(n)]


def _project(K, w2c, X):
    """Pixel (COLMAP convention) of world point X [3] through K [3,3] and w2c [4,4]."""
    p = (np.asarray(w2c) @ np.append(X, 1.0))[:3]
    uv = np.asarray(K) @ p
    return uv[:2] / uv[2]


# --------------------------------------------------------------------------- scene layout

SCENE_K = np.array([[50.0, 0.0, 20.0], [0.0, 52.0, 12.0], [0.0, 0.0, 1.0]])


def make_scene(root: Path, n=5, h=24, w=40, cameras=True):
    frames = _images(n, h, w, seed=1)
    backgrounds = _images(n, h, w, seed=2)
    rng = np.random.default_rng(3)
    masks = [rng.random((h, w)) > 0.7 for _ in range(n)]
    w2cs = []
    for i in range(n):
        io.write_image(root / "frames" / f"{i:05d}.png", frames[i])
        io.write_image(root / "background" / f"{i:05d}.png", backgrounds[i])
        io.write_mask(root / "masks" / f"{i:05d}.png", masks[i])
        w2c = np.eye(4)
        w2c[:3, 3] = [0.1 * i, -0.05 * i, 2.0]
        w2cs.append(w2c)
    if cameras:
        io.write_json(root / "cameras.json", {
            "width": w, "height": h, "fps": 24, "K": SCENE_K.tolist(),
            "frames": [{"file": f"frames/{i:05d}.png", "world_to_camera": w2cs[i].tolist()}
                       for i in range(n)]})
    return frames, backgrounds, masks, w2cs


def test_scene_round_trip_frames_exact_and_gt_hidden(tmp_path):
    frames, backgrounds, masks, w2cs = make_scene(tmp_path)
    src = open_source(tmp_path)
    assert src.kind == "scene" and detect_kind(tmp_path) == "scene"
    assert (src.num_frames, src.width, src.height) == (5, 40, 24)
    assert src.frame_names == ["00000", "00001", "00002", "00003", "00004"]
    for i in range(5):
        np.testing.assert_array_equal(src.read_frame(i), frames[i])
    # cameras.json is ground truth: the source must not expose it
    assert src.K is None and src.world_to_camera is None and src.fps is None
    assert src.files_for_hash() == [tmp_path / "frames" / f"{i:05d}.png" for i in range(5)]

    gt = load_ground_truth(tmp_path)
    assert gt.has_masks and gt.has_background and gt.has_cameras
    for i in range(5):
        np.testing.assert_array_equal(gt.read_mask(i), masks[i])
        np.testing.assert_array_equal(gt.read_background(i), backgrounds[i])
        np.testing.assert_array_equal(gt.world_to_camera[i], w2cs[i])
    np.testing.assert_array_equal(gt.K, SCENE_K)


def test_range_and_stride_select_the_right_frames(tmp_path):
    frames, *_ = make_scene(tmp_path, n=7)
    src = open_source(tmp_path, {"start": 1, "end": 6, "stride": 2})
    assert src.frame_names == ["00001", "00003", "00005"]
    for i, j in enumerate([1, 3, 5]):
        np.testing.assert_array_equal(src.read_frame(i), frames[j])
    gt = load_ground_truth(tmp_path, {"start": 1, "end": 6, "stride": 2})
    assert gt.frame_names == src.frame_names
    np.testing.assert_array_equal(gt.world_to_camera[1][:3, 3], [0.1 * 3, -0.05 * 3, 2.0])
    # an end past the last frame is clipped
    assert open_source(tmp_path, {"start": 4, "end": 100}).frame_names == ["00004", "00005",
                                                                           "00006"]


def test_plain_frame_folder_is_sorted_naturally(tmp_path):
    imgs = _smooth_images(3, 32, 40, seed=5)
    for name, img in zip(["f10.jpg", "f2.png", "f1.png"], imgs):
        io.write_image(tmp_path / name, img)
    (tmp_path / "notes.txt").write_text("ignored")
    src = open_source(tmp_path)
    assert src.kind == "frames"
    assert src.frame_names == ["f1", "f2", "f10"]
    np.testing.assert_array_equal(src.read_frame(0), imgs[2])
    np.testing.assert_array_equal(src.read_frame(1), imgs[1])
    assert np.abs(src.read_frame(2).astype(int) - imgs[0]).mean() < 3  # JPEG: close
    gt = load_ground_truth(tmp_path)
    assert not (gt.has_masks or gt.has_background or gt.has_cameras)


# --------------------------------------------------------------------------- resize


def test_max_side_scales_K_exactly_and_the_projection_with_it(tmp_path):
    # 41x24 -> 16x9.37 rounds to 16x9: the two axes scale differently (0.390 vs 0.375)
    make_scene(tmp_path, n=3, h=24, w=41)
    src = open_source(tmp_path, SourceOptions(max_side=16))
    assert (src.width, src.height) == (16, 9)
    assert src.read_frame(0).shape == (9, 16, 3)
    gt0 = load_ground_truth(tmp_path)
    gt = load_ground_truth(tmp_path, {"max_side": 16})
    sx, sy = 16 / 41, 9 / 24
    np.testing.assert_allclose(gt.K, [[50 * sx, 0, 20 * sx], [0, 52 * sy, 12 * sy], [0, 0, 1]],
                               rtol=0, atol=1e-12)
    X = np.array([0.3, -0.2, 1.0])
    uv0 = _project(gt0.K, gt0.world_to_camera[1], X)
    uv = _project(gt.K, gt.world_to_camera[1], X)
    np.testing.assert_allclose(uv, uv0 * [sx, sy], rtol=0, atol=1e-12)
    assert gt.read_mask(0).shape == (9, 16) and gt.read_background(0).shape == (9, 16, 3)


def test_resize_keeps_image_content_where_the_scaled_K_says(tmp_path):
    """A Gaussian blob's centroid (continuous coordinates, pixel centres at +0.5) moves by
    exactly the per-axis scale: the resize is consistent with K' = diag(sx, sy, 1) K.
    (Without the +0.5 convention the error would be 0.5 * (1 - s) = 0.3 px here.)"""
    h, w = 96, 160
    y, x = np.mgrid[0:h, 0:w] + 0.5
    cx, cy = 61.3, 40.7
    blob = np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * 6.0 ** 2))
    img = np.repeat((blob * 255).round().astype(np.uint8)[:, :, None], 3, axis=2)
    for i in range(2):
        io.write_image(tmp_path / f"{i}.png", img)
    src = open_source(tmp_path, {"max_side": 64})
    assert (src.width, src.height) == (64, 38)
    small = src.read_frame(0)[:, :, 0].astype(np.float64)
    ys, xs = np.mgrid[0:src.height, 0:src.width] + 0.5
    centroid = [(small * xs).sum() / small.sum(), (small * ys).sum() / small.sum()]
    np.testing.assert_allclose(centroid, [cx * 64 / 160, cy * 38 / 96], atol=0.05)


# --------------------------------------------------------------------------- video


def _write_video(path, n, size=(64, 48), fps=12.0):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert writer.isOpened(), "OpenCV cannot write MJPG .avi here"
    for i in range(n):
        frame = np.zeros((size[1], size[0], 3), np.uint8)
        frame[:, :, 0] = 20 * i          # blue in BGR: grows with the frame index
        frame[:, :, 2] = 200 - 20 * i    # red in BGR: shrinks
        frame[: size[1] // 2, :, 1] = 255  # green on the top half only
        writer.write(frame)
    writer.release()


def test_video_round_trip(tmp_path):
    path = tmp_path / "clip.avi"
    _write_video(path, 8)
    src = open_source(path)
    assert src.kind == "video" and detect_kind(path) == "video"
    assert (src.num_frames, src.width, src.height) == (8, 64, 48)
    assert src.fps == pytest.approx(12.0)
    assert src.K is None and src.world_to_camera is None
    assert src.files_for_hash() == [path]
    for i in [0, 5, 2, 7, 7, 3]:  # out of order and repeated: reopens as needed
        rgb = src.read_frame(i).astype(np.float64)
        assert rgb[:, :, 2].mean() == pytest.approx(20 * i, abs=3)      # blue
        assert rgb[:, :, 0].mean() == pytest.approx(200 - 20 * i, abs=3)  # red
        assert rgb[:20, :, 1].mean() > 240 and rgb[28:, :, 1].mean() < 15

    strided = open_source(path, {"start": 1, "stride": 3, "max_side": 32})
    assert strided.frame_names == ["00001", "00004", "00007"]
    assert strided.fps == pytest.approx(4.0)
    assert strided.read_frame(2).shape == (24, 32, 3)
    assert strided.read_frame(2)[:, :, 2].mean() == pytest.approx(140, abs=3)


def test_video_with_no_frames_and_garbage_video(tmp_path):
    empty = tmp_path / "empty.avi"
    _write_video(empty, 0)
    with pytest.raises(DshgsError, match=r"empty\.avi has 0 decodable frames"):
        open_source(empty)
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"garbage" * 50)
    with pytest.raises(DshgsError, match=r"junk\.mp4"):
        open_source(junk)
    one = tmp_path / "one.avi"
    _write_video(one, 1)
    with pytest.raises(DshgsError, match="at least 2 frames"):
        open_source(one)


# --------------------------------------------------------------------------- Waymo

# Hand-made EmerNeRF-layout scene. Vehicle at world (10, 5, 0) facing world +y
# (yaw 90 deg): vehicle x (forward) = world +y, vehicle y (left) = world -x, z = up.
# Camera 0 sits 1.5 m ahead and 2 m above the vehicle origin, looking forward
# (identity rotation in Waymo camera axes) -> camera centre at world (10, 6.5, 2).
# Camera 1 sits at the same place looking LEFT (yawed +90 deg w.r.t. the vehicle).
# The world point X = (9, 26.5, 2.5) is 20 m ahead of camera 0, 1 m to its left, 0.5 m up.
EGO0 = np.array([[0.0, -1.0, 0.0, 10.0], [1.0, 0.0, 0.0, 5.0], [0.0, 0.0, 1.0, 0.0],
                 [0.0, 0.0, 0.0, 1.0]])
EGO1 = EGO0.copy()
EGO1[:3, 3] = [10.0, 7.0, 0.0]  # t=1: 2 m further forward, the point is now 18 m ahead
EGO2 = EGO0.copy()
EGO2[:3, 3] = [10.0, 8.0, 0.0]
EXT0 = np.array([[1.0, 0.0, 0.0, 1.5], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 2.0],
                 [0.0, 0.0, 0.0, 1.0]])
EXT1 = np.array([[0.0, -1.0, 0.0, 1.5], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 2.0],
                 [0.0, 0.0, 0.0, 1.0]])
INTR0 = [100.0, 110.0, 32.3, 24.1, 0.01, -0.002, 0.0003, 0.0004, 0.00005]
INTR1 = [90.0, 91.0, 30.0, 20.0, 0.0, 0.0, 0.0, 0.0, 0.0]
X_WORLD = np.array([9.0, 26.5, 2.5])


def make_waymo(root: Path, h=48, w=64, n=3):
    for d in ("images", "intrinsics", "extrinsics", "ego_pose", "dynamic_masks"):
        (root / d).mkdir(parents=True)
    imgs = _smooth_images(n, h, w, seed=9)
    for t, ego in enumerate([EGO0, EGO1, EGO2][:n]):
        np.savetxt(root / "ego_pose" / f"{t:03d}.txt", ego)
        for cam in (0, 1):
            io.write_image(root / "images" / f"{t:03d}_{cam}.jpg", imgs[t])
        io.write_mask(root / "dynamic_masks" / f"{t:03d}_0.png",
                      np.arange(h * w).reshape(h, w) % (t + 2) == 0)
    np.savetxt(root / "intrinsics" / "0.txt", INTR0)
    np.savetxt(root / "intrinsics" / "1.txt", INTR1)
    np.savetxt(root / "extrinsics" / "0.txt", EXT0)
    np.savetxt(root / "extrinsics" / "1.txt", EXT1)
    return imgs


def test_waymo_projects_a_known_world_point_to_the_hand_computed_pixel(tmp_path):
    make_waymo(tmp_path)
    src = open_source(tmp_path)
    assert src.kind == "waymo" and detect_kind(tmp_path) == "waymo"
    assert src.frame_names == ["000_0", "001_0", "002_0"]
    assert (src.width, src.height) == (64, 48) and src.fps == 10.0
    # K used as given (Waymo's cx, cy are already in the COLMAP convention: no +0.5)
    np.testing.assert_array_equal(src.K, [[100, 0, 32.3], [0, 110, 24.1], [0, 0, 1]])
    np.testing.assert_array_equal(src.distortion, INTR0[4:])
    # t=0: OpenCV camera coords (x right, y down, z fwd) = (-1, -0.5, 20)
    #   u = 100 * (-1 / 20) + 32.3 = 27.3,  v = 110 * (-0.5 / 20) + 24.1 = 21.35
    np.testing.assert_allclose(src.world_to_camera[0] @ np.append(X_WORLD, 1),
                               [-1.0, -0.5, 20.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(_project(src.K, src.world_to_camera[0], X_WORLD),
                               [27.3, 21.35], atol=1e-12)
    # t=1: 18 m ahead -> u = 32.3 - 100/18, v = 24.1 - 55/18
    np.testing.assert_allclose(_project(src.K, src.world_to_camera[1], X_WORLD),
                               [32.3 - 100 / 18, 24.1 - 55 / 18], atol=1e-12)
    for m in src.world_to_camera:  # rigid, right-handed
        np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0)


def test_waymo_other_camera_and_resize(tmp_path):
    make_waymo(tmp_path)
    # camera 1 looks left: a point 5 m to the left of camera 1's centre (world (5, 6.5, 2))
    # and 1 m up is straight ahead of it and above the centre: (0, -1, 5) in OpenCV axes
    #   u = 90 * 0 + 30 = 30,  v = 91 * (-1 / 5) + 20 = 1.8
    src1 = open_source(tmp_path, {"camera": 1, "end": 2})
    assert src1.frame_names == ["000_1", "001_1"]
    np.testing.assert_allclose(_project(src1.K, src1.world_to_camera[0], [5.0, 6.5, 3.0]),
                               [30.0, 1.8], atol=1e-12)
    # resize: 64x48 -> 32x24; the projection scales by exactly 0.5 on both axes
    small = open_source(tmp_path, {"max_side": 32})
    assert small.read_frame(0).shape == (24, 32, 3)
    np.testing.assert_allclose(_project(small.K, small.world_to_camera[0], X_WORLD),
                               [27.3 / 2, 21.35 / 2], atol=1e-12)
    assert set(small.files_for_hash()) == {
        *(tmp_path / "images" / f"{t:03d}_0.jpg" for t in range(3)),
        tmp_path / "intrinsics" / "0.txt", tmp_path / "extrinsics" / "0.txt",
        *(tmp_path / "ego_pose" / f"{t:03d}.txt" for t in range(3))}
    with pytest.raises(DshgsError, match=r"source.camera=4.*cameras available: 0, 1"):
        open_source(tmp_path, {"camera": 4})


def test_waymo_ground_truth_and_ingest(tmp_path):
    imgs = make_waymo(tmp_path / "016")
    gt = load_ground_truth(tmp_path / "016", {"start": 1})
    assert gt.frame_names == ["001_0", "002_0"] and gt.has_masks and gt.has_cameras
    np.testing.assert_array_equal(gt.read_mask(0), np.arange(48 * 64).reshape(48, 64) % 3 == 0)
    src = open_source(tmp_path / "016", {"start": 1})
    out = tmp_path / "art"
    assert ingest(src, out, progress=False) == {"kind": "waymo", "frames": 2, "width": 64,
                                                "height": 48, "K_source": "source"}
    cam = json.loads((out / "camera.json").read_text())
    assert cam["K_source"] == "source" and cam["fps"] == 10.0
    np.testing.assert_allclose(_project(cam["K"], cam["world_to_camera"][0], X_WORLD),
                               [32.3 - 100 / 18, 24.1 - 55 / 18], atol=1e-12)
    assert cam["frame_names"] == ["001_0", "002_0"]
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["00000.png", "00001.png"]
    np.testing.assert_array_equal(io.read_image(out / "frames" / "00000.png"),
                                  io.read_image(tmp_path / "016" / "images" / "001_0.jpg"))
    assert np.abs(io.read_image(out / "frames" / "00001.png").astype(int) - imgs[2]).mean() < 3


# --------------------------------------------------------------------------- ingest


def test_ingest_scene_writes_frames_camera_and_source(tmp_path):
    frames, *_ = make_scene(tmp_path / "scene", n=4, h=24, w=40)
    src = open_source(tmp_path / "scene", {"stride": 2, "max_side": 20})
    out = tmp_path / "art"
    assert ingest(src, out, progress=False)["frames"] == 2
    names = sorted(p.name for p in (out / "frames").iterdir())
    assert names == ["00000.png", "00001.png"]
    for i in range(2):
        np.testing.assert_array_equal(io.read_image(out / "frames" / names[i]), src.read_frame(i))
    np.testing.assert_array_equal(src.read_frame(1),
                                  cv2.resize(frames[2], (20, 12), interpolation=cv2.INTER_AREA))
    cam = json.loads((out / "camera.json").read_text())
    assert (cam["width"], cam["height"], cam["fps"]) == (20, 12, None)
    assert cam["K_source"] == "guess" and cam["world_to_camera"] is None  # GT stays hidden
    assert cam["K"] == [[24.0, 0.0, 10.0], [0.0, 24.0, 6.0], [0.0, 0.0, 1.0]]  # 1.2*max(W,H)
    assert cam["frame_names"] == ["00000", "00002"]
    meta = json.loads((out / "source.json").read_text())
    assert meta["kind"] == "scene" and meta["root"] == str((tmp_path / "scene").resolve())
    assert meta["options"] == {"start": 0, "end": None, "stride": 2, "max_side": 20, "camera": 0, "focal": None}
    assert meta["native_size"] == [40, 24]


# --------------------------------------------------------------------------- DAVIS


def test_davis_like_folder_from_tmp(tmp_path):
    imgs = _images(3, 12, 16, seed=11)
    rng = np.random.default_rng(12)
    masks = [rng.random((12, 16)) > 0.5 for _ in range(3)]
    for i in range(3):
        io.write_image(tmp_path / "seq" / "frames" / f"{i:05d}.jpg", imgs[i])
        io.write_mask(tmp_path / "seq" / "masks" / f"{i:05d}.png", masks[i])
    assert detect_kind(tmp_path / "seq") == "davis"
    gt = load_ground_truth(tmp_path / "seq")
    np.testing.assert_array_equal(gt.read_mask(2), masks[2])
    assert not gt.has_background and not gt.has_cameras


def test_original_davis_tree(tmp_path):
    seq = tmp_path / "DAVIS" / "JPEGImages" / "480p" / "cows"
    ann = tmp_path / "DAVIS" / "Annotations" / "480p" / "cows"
    rng = np.random.default_rng(13)
    masks = [rng.random((12, 16)) > 0.5 for _ in range(3)]
    for i, img in enumerate(_images(3, 12, 16, seed=14)):
        io.write_image(seq / f"{i:05d}.jpg", img)
        io.write_mask(ann / f"{i:05d}.png", masks[i])
    src = open_source(seq)
    assert src.kind == "davis" and src.num_frames == 3
    gt = load_ground_truth(seq)
    for i in range(3):
        np.testing.assert_array_equal(gt.read_mask(i), masks[i])


@pytest.mark.data
def test_davis_blackswan_from_shared_data(tmp_path):
    root = DATA / "davis" / "blackswan"
    if not root.is_dir():
        pytest.skip(f"DAVIS data not found at {root} (set DSHGS_DATA to ../shared/data)")
    src = open_source(root)
    assert src.kind == "davis"
    assert (src.num_frames, src.width, src.height) == (50, 854, 480)
    assert src.K is None and src.world_to_camera is None
    first = root / "frames" / "00000.jpg"
    np.testing.assert_array_equal(src.read_frame(0), cv2.imread(str(first))[:, :, ::-1])
    gt = load_ground_truth(root)
    assert sum(f is not None for f in gt.mask_files) == 50
    m = gt.read_mask(0)
    assert m.shape == (480, 854) and 0.02 < m.mean() < 0.3  # one swan, ~10% of the frame
    small = open_source(root, {"max_side": 480, "end": 3})
    assert (small.width, small.height) == (480, 270)
    assert load_ground_truth(root, {"max_side": 480, "end": 3}).read_mask(0).shape == (270, 480)


# --------------------------------------------------------------------------- errors


def test_errors_are_one_line_and_name_the_problem(tmp_path):
    def err(path, options=None, match=""):
        with pytest.raises(DshgsError, match=match) as e:
            src = open_source(path, options)
            for i in range(src.num_frames):
                src.read_frame(i)
        assert "\n" not in str(e.value)
        return str(e.value)

    err(tmp_path / "missing", match="missing does not exist")
    (tmp_path / "empty").mkdir()
    err(tmp_path / "empty", match="empty holds no .png/.jpg/.exr/.tif frames")
    (tmp_path / "scene_empty" / "frames").mkdir(parents=True)
    err(tmp_path / "scene_empty", match="frames holds no")

    one = tmp_path / "one"
    io.write_image(one / "a.png", _images(1, 8, 8, 0)[0])
    err(one, match="only 1 frame; at least 2 frames are needed")
    err(one / "a.png", match="single image; at least 2 frames")

    mixed = tmp_path / "mixed"
    for name, (h, w) in [("0.png", (8, 10)), ("1.png", (8, 10)), ("2.png", (9, 10)),
                         ("3.png", (7, 10))]:
        io.write_image(mixed / name, np.zeros((h, w, 3), np.uint8))
    msg = err(mixed, match=r"2\.png is 10x9 but 0\.png is 10x8; all frames must share")
    assert "3.png" not in msg

    bad = tmp_path / "bad"
    for i, img in enumerate(_images(3, 8, 8, 1)):
        io.write_image(bad / f"{i}.png", img)
    (bad / "1.png").write_bytes(b"this is not a png")
    err(bad, match=r"1\.png")
    trunc = tmp_path / "trunc"
    for i, img in enumerate(_images(3, 32, 32, 2)):
        io.write_image(trunc / f"{i}.jpg", img)
    data = (trunc / "2.jpg").read_bytes()
    (trunc / "2.jpg").write_bytes(data[: len(data) // 2])  # header intact, body cut
    err(trunc, match=r"2\.jpg is truncated")

    ok = tmp_path / "ok"
    for i, img in enumerate(_images(3, 8, 8, 3)):
        io.write_image(ok / f"{i}.png", img)
    err(ok, {"start": 3}, match="source.start=3 is past the last frame")
    err(ok, {"start": 1, "stride": 5}, match="keep 1 of the 3 frames.*at least 2")
    err(ok, {"strde": 2}, match="unknown source option.*strde")
    err(ok, {"stride": 0}, match="source.stride=0 must be an integer >= 1")
    err(ok, {"start": 2, "end": 2}, match="source.end=2 must be greater")
    (tmp_path / "x.xyz").write_text("?")
    err(tmp_path / "x.xyz", match="neither a folder nor a known video type")


# --------------------------------------------------------------------------- nothing left out unnamed (issue 21)


def test_frames_folder_names_every_entry_it_leaves_out(tmp_path, caplog):
    """Entries of a frames folder that are not frames are left out, and each is named with
    its reason: in one warning, in source.json and in the manifest counts."""
    src = tmp_path / "src"
    for i, img in enumerate(_images(3, 24, 32, seed=4)):
        io.write_image(src / f"{i:05d}.png", img)
    (src / "notes.txt").write_text("not a frame")
    io.write_exr(src / "depth.exr", {"Z": np.zeros((4, 4), np.float32)})
    (src / "y.png").mkdir()
    (src / "z.png").symlink_to(src / "missing.png")
    os.mkfifo(src / "f.png")
    (src / ".DS_Store").write_bytes(b"\0")
    reasons = {"notes.txt": "not a PNG/JPEG/EXR/TIFF frame (.txt)",
               "depth.exr": "a .exr beside PNG/JPEG frames (a data pass, not a frame)",
               "y.png": "a folder", "z.png": "a dangling symlink",
               "f.png": "not a regular file (a FIFO, device or socket)", ".DS_Store": "a hidden file"}
    with caplog.at_level("WARNING", logger="dshgs.source"):
        s = open_source(src)
    assert s.frame_names == ["00000", "00001", "00002"]
    assert {d["file"]: d["reason"] for d in s.skipped} == reasons
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "left out 6 input entries" in warnings[0]
    for name, why in reasons.items():
        assert f"{name!r} ({why})" in warnings[0]
    counts = ingest(s, tmp_path / "out", progress=False)
    assert counts["skipped_count"] == 6 and f"notes.txt: {reasons['notes.txt']}" in counts["skipped"]
    meta = json.loads((tmp_path / "out" / "source.json").read_text())
    assert {d["file"]: d["reason"] for d in meta["skipped"]} == reasons


def test_a_clean_folder_warns_nothing_and_records_an_empty_skip_list(tmp_path, caplog):
    src = tmp_path / "src"
    for i, img in enumerate(_images(2, 24, 32, seed=5)):
        io.write_image(src / f"{i:05d}.png", img)
    with caplog.at_level("WARNING", logger="dshgs.source"):
        counts = ingest(open_source(src), tmp_path / "out", progress=False)
    assert not [r for r in caplog.records if r.levelname == "WARNING"]
    assert "skipped" not in counts  # the manifest says nothing when nothing was left out
    assert json.loads((tmp_path / "out" / "source.json").read_text())["skipped"] == []


def test_waymo_names_images_that_are_no_cameras_image(tmp_path, caplog):
    make_waymo(tmp_path)
    (tmp_path / "images" / "readme.txt").write_text("x")
    (tmp_path / "images" / "front.jpg").write_bytes((tmp_path / "images" / "000_0.jpg").read_bytes())
    (tmp_path / "images" / "003_0.jpg").mkdir()
    with caplog.at_level("WARNING", logger="dshgs.source"):
        s = open_source(tmp_path)
    assert s.frame_names == ["000_0", "001_0", "002_0"]  # other cameras' images are not "left out"
    assert {d["file"]: d["reason"] for d in s.skipped} == {
        "images/003_0.jpg": "a folder", "images/readme.txt": "not a PNG/JPEG/EXR/TIFF frame (.txt)",
        "images/front.jpg": "not named {t:03d}_0.jpg"}
    assert any("images/readme.txt" in r.getMessage() for r in caplog.records)


def test_a_video_that_stops_decoding_names_the_frames_it_loses(tmp_path, caplog):
    """An MJPG AVI whose last frames are cut off: the container still declares them, so the
    frames that do not decode are named."""
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 24))
    for img in _images(8, 24, 32, seed=6):
        w.write(img)
    w.release()
    data = path.read_bytes()
    starts = [i for i in range(len(data) - 1) if data[i:i + 2] == b"\xff\xd8"]
    path.write_bytes(data[:starts[5]])  # frames 5..7 gone, the header still says 8
    with caplog.at_level("WARNING", logger="dshgs.source"):
        s = open_source(path)
    assert s.num_frames == 5
    assert s.skipped == [{"file": "clip.avi frames 5..7",
                          "reason": "could not be decoded (the container declares 8 frames, 5 decode); "
                                    "re-encode the video to keep them"}]
    assert any("clip.avi frames 5..7" in r.getMessage() for r in caplog.records)


# --------------------------------------------------------------------------- dataset names (issue 21)


def test_dataset_name_of_a_video_drops_the_extension(tmp_path):
    from dshgs.sources.naming import default_dataset_name

    _write_video(tmp_path / "libby.mp4", 3)
    _write_video(tmp_path / "My Clip (1).MOV", 3)
    (tmp_path / "dog.v2").mkdir()
    assert default_dataset_name(tmp_path / "libby.mp4") == "libby"
    assert default_dataset_name(tmp_path / "My Clip (1).MOV") == "My-Clip-1"
    assert default_dataset_name(tmp_path / "dog.v2") == "dog.v2"  # a folder keeps its whole name
    # the old spelling stays in use while the store has only it, so its artifacts stay cached
    store = tmp_path / "artifacts"
    (store / "libby.mp4").mkdir(parents=True)
    assert default_dataset_name(tmp_path / "libby.mp4", store) == "libby.mp4"
    (store / "libby").mkdir()
    assert default_dataset_name(tmp_path / "libby.mp4", store) == "libby"


def test_two_sources_under_one_derived_name_are_refused(tmp_path):
    from dshgs.sources.naming import check_same_source

    video, folder = tmp_path / "a" / "libby.mp4", tmp_path / "b" / "libby"
    latest = {"source": str(video.resolve())}
    check_same_source("libby", video, latest, named=False)  # the same source: fine
    check_same_source("libby", folder, None, named=False)  # nothing there yet: fine
    check_same_source("libby", folder, latest, named=True)  # --name given: the user chose
    with pytest.raises(DshgsError) as e:
        check_same_source("libby", folder, latest, named=False)
    msg = str(e.value)
    assert "libby.mp4" in msg and str(folder) in msg and "--name" in msg and "\n" not in msg


def test_source_focal_gives_a_video_without_intrinsics_its_lens(tmp_path):
    folder = tmp_path / "clip"
    folder.mkdir()
    for i, img in enumerate(_images(2, 24, 40, seed=4)):
        io.write_image(folder / f"{i:03d}.png", img)
    ingest(open_source(folder, {"focal": 0.6, "max_side": 20}), tmp_path / "a", progress=False)
    cam = json.loads((tmp_path / "a" / "camera.json").read_text())
    # 0.6 x the longer side of the kept frames (20 px), principal point at the centre: given
    assert cam["K"] == [[12.0, 0.0, 10.0], [0.0, 12.0, 6.0], [0.0, 0.0, 1.0]]
    assert cam["K_source"] == "source"
    with pytest.raises(DshgsError, match=r"source.focal=0 must be a number in \[0.05, 20\]"):
        SourceOptions.from_dict({"focal": 0})
    # a source with its own K: the option is refused before anything is written
    make_waymo(tmp_path / "016")
    with pytest.raises(DshgsError, match="gives its own intrinsics"):
        ingest(open_source(tmp_path / "016", {"focal": 0.6}), tmp_path / "b", progress=False)
    assert not (tmp_path / "b" / "frames").exists()
