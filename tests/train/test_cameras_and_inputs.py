"""What the trainers read (train/cameras.py, train/inputs.py): normalised cameras, resized
intrinsics, static weights, points."""
import json

import numpy as np
import pytest
import torch

from dshgs import io
from dshgs.errors import DshgsError
from dshgs.train.cameras import Normalization, load_cameras, read_normalization
from dshgs.artifacts import read_points
from dshgs.train.inputs import static_weights
from dshgs.synth.oracle import backproject, write_points_model


def _rot(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _project(T, K, X):
    c = X @ T[:3, :3].T + T[:3, 3]
    return c[:, :2] / c[:, 2:] @ K[:2, :2].T + K[:2, 2], c[:, 2]


def _write(tmp_path, poses, W=64, H=48):
    K = np.array([[50.0, 0, W / 2], [0, 55.0, H / 2], [0, 0, 1]])
    frames = [{"file": f"frames/{i:05d}.png", "world_to_camera": None if T is None else T.tolist()}
              for i, T in enumerate(poses)]
    (tmp_path / "cameras.json").write_text(json.dumps({"width": W, "height": H, "fps": 10,
                                                       "K": K.tolist(), "frames": frames}))
    return K


def test_normalised_cameras_project_normalised_points_to_the_same_pixels(tmp_path):
    rng = np.random.default_rng(0)
    poses = []
    for i in range(3):
        T = np.eye(4)
        T[:3, :3] = _rot(i)
        T[:3, 3] = rng.normal(size=3) * 3 + [0, 0, 20]
        poses.append(T)
    poses.insert(1, None)
    K = _write(tmp_path, poses)
    norm = Normalization(np.array([1.0, -2.0, 3.0]), 0.125)
    cams = load_cameras(tmp_path / "cameras.json", norm, 4)
    assert cams.frame_ids == [0, 2, 3]
    X = rng.normal(size=(50, 3))
    Xn = norm.apply(X)
    for c, i in enumerate(cams.frame_ids):
        uv, z = _project(poses[i], K, X)
        uvn, zn = _project(cams.viewmats[c].double().numpy(), cams.Ks[c].double().numpy(), Xn)
        assert np.abs(uv - uvn).max() < 1e-3      # float32 viewmats
        assert np.allclose(zn, z * norm.scale, rtol=1e-5)
        # the centre of the normalised camera is the normalised centre
        C = np.linalg.inv(poses[i])[:3, 3]
        assert np.allclose(cams.centers()[c].numpy(), norm.apply(C[None])[0], atol=1e-4)


def test_interpolated_poses_are_rendered_from_but_never_trained_on(tmp_path):
    """04 marks each pose's source; an interpolated one is a guess between registered
    neighbours: the trainers leave it out, the renders use it (exactly as written)."""
    poses = [np.eye(4) for _ in range(4)]
    for i, T in enumerate(poses):
        T[:3, 3] = [0.1 * i, 0, 5]
    poses[3] = None
    _write(tmp_path, poses)
    d = json.loads((tmp_path / "cameras.json").read_text())
    for f, src in zip(d["frames"], ["sfm", "interpolated", "registered", None]):
        if src:
            f["pose_source"] = src
    (tmp_path / "cameras.json").write_text(json.dumps(d))
    from dshgs.train.cameras import read_pose_sources

    assert read_pose_sources(tmp_path / "cameras.json") == ["sfm", "interpolated", "registered", None]
    norm = Normalization(np.zeros(3), 0.5)
    assert load_cameras(tmp_path / "cameras.json", norm, 4).frame_ids == [0, 2]
    posed = load_cameras(tmp_path / "cameras.json", norm, 4, interpolated=True)
    assert posed.frame_ids == [0, 1, 2]
    np.testing.assert_allclose(posed.viewmats[1].numpy(), norm.world_to_camera(poses[1]), atol=1e-6)
    # a cameras.json written before pose_source existed: every pose counts as the mapper's
    _write(tmp_path, poses)
    assert read_pose_sources(tmp_path / "cameras.json") == ["sfm", "sfm", "sfm", None]


def test_resized_intrinsics_keep_colmap_convention(tmp_path):
    K = _write(tmp_path, [np.eye(4)])
    cams = load_cameras(tmp_path / "cameras.json", Normalization(np.zeros(3), 1.0), 1)
    half = cams.at_size(32, 24)
    # a point at the full image's pixel-edge coordinate (u, v) lands at (u/2, v/2)
    X = np.array([[0.3, -0.2, 2.0]])
    uv, _ = _project(np.eye(4), K, X)
    uvh, _ = _project(np.eye(4), half.Ks[0].double().numpy(), X)
    assert np.allclose(uvh, uv / 2, atol=1e-5)
    assert np.allclose(half.Ks[0].numpy(), np.array([[25.0, 0, 16], [0, 27.5, 12], [0, 0, 1]]))
    assert torch.allclose(half.at_size(64, 48).Ks, cams.Ks)


def test_wrong_frame_count_and_bad_normalization_are_clear_errors(tmp_path):
    _write(tmp_path, [np.eye(4), np.eye(4)])
    with pytest.raises(DshgsError, match="lists 2 frames but the source has 3"):
        load_cameras(tmp_path / "cameras.json", Normalization(np.zeros(3), 1.0), 3)
    (tmp_path / "normalization.json").write_text(json.dumps({"center": [0, 0, 0], "scale": -1}))
    with pytest.raises(DshgsError, match="scale > 0"):
        read_normalization(tmp_path / "normalization.json")


def test_static_weights_exclude_any_partly_dynamic_low_res_pixel(tmp_path):
    m = np.zeros((8, 8), bool)
    m[2, 3] = True           # one dynamic pixel at full size
    io.write_mask(tmp_path / "masks" / "00000.png", m)
    w, frac = static_weights(tmp_path / "masks", [0, 1], (8, 8), 4, 4)
    assert w.shape == (2, 4, 4)
    expect = np.ones((4, 4), np.float32)
    expect[1, 1] = 0.0        # the 2x2 block holding (2, 3)
    assert np.array_equal(w[0].numpy(), expect)
    assert float(w[1].min()) == 1.0   # no mask file: nothing moves
    assert frac == [1 / 64, 0.0]
    wd, _ = static_weights(tmp_path / "masks", [0], (8, 8), 8, 8, dilate_px=1)
    assert int((wd[0] == 0).sum()) == 5   # the cross of the 3x3 ellipse


def test_points_round_trip_and_backprojection(tmp_path):
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(20, 3))
    rgb = rng.integers(0, 255, (20, 3)).astype(np.uint8)
    K = np.array([[40.0, 0, 16], [0, 40.0, 12], [0, 0, 1]])
    write_points_model(tmp_path / "sparse", xyz, rgb, 32, 24, K)
    p, c = read_points(tmp_path / "sparse")
    order = np.argsort(p[:, 0])
    assert np.allclose(p[order], xyz[np.argsort(xyz[:, 0])])
    assert np.array_equal(c[order], rgb[np.argsort(xyz[:, 0])])
    # back-projection inverts projection (pixel centres at index + 0.5)
    T = np.eye(4)
    T[:3, :3] = _rot(5)
    T[:3, 3] = [0.1, 0.2, 5.0]
    depth = np.full((24, 32), 3.0, np.float32)
    pix = np.array([[0, 0], [31, 23], [10, 7]])
    X = backproject(depth, K, T, pix)
    uv, z = _project(T, K, X)
    assert np.allclose(uv, pix + 0.5) and np.allclose(z, 3.0)
