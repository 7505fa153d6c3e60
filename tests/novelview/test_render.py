"""`dshgs render` on a small real run (tests/export_world.py): an input view renders what
06 wrote to render/ (and the static layer what it wrote to background/), the mp4 is H.264
with the requested number of frames and size, and the camera paths are what they say."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import export_world as W
from dshgs.cli import main
from dshgs.export.locate import artifact_of
from dshgs.novelview.paths import camera_path, focus_point
from dshgs.novelview.hybrid_scene import load_hybrid
from dshgs.novelview.render_path import parse_times, render_views

imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg", reason="imageio-ffmpeg is a dependency (pip install -e .)")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    p, store, scene = W.real_run(tmp_path_factory)
    return p, store, scene, load_hybrid(p, store)


def _cli(run, out, *args):
    p, store, _, _ = run
    pipe = Path(p.source_path).parent / "pipe" / "pipeline.yaml"
    assert main(["render", p.dataset, "--out", str(out), "--config", str(pipe), "--artifacts", str(store.root),
                 *map(str, args)]) == 0


def _decode(path):
    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    frames = [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in gen]
    return meta, frames


def _psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * np.log10(255.0 ** 2 / max(mse, 1e-12))


@pytest.mark.parametrize("layer,folder", [("composite", "render"), ("static", "background")])
def test_input_views_are_06s_renders(run, layer, folder):
    p, store, _, scene = run
    assert scene.dynamic is not None and len(scene.dynamic) > 0
    art = artifact_of(p, store, "06_dynamic")
    views = list(render_views(scene, scene.viewmats.numpy(), [float(t) for t in scene.times], layer))
    assert len(views) == W.FRAMES
    for i, img in enumerate(views):
        ref = cv2.imread(str(art / folder / f"{i:05d}.png"), cv2.IMREAD_COLOR)[:, :, ::-1]
        d = np.abs(img.astype(int) - ref.astype(int))
        assert d.max() <= 2 and d.mean() < 0.05, (i, d.max(), d.mean())


def test_render_cli_writes_h264_with_the_requested_frames(run, tmp_path):
    out = tmp_path / "spiral.mp4"
    _cli(run, out, "--path", "spiral", "--frames", 12, "--size", "100x60")
    meta, frames = _decode(out)
    assert meta["codec"] == "h264" and tuple(meta["size"]) == (100, 60)
    assert len(frames) == 12
    assert np.std([f.astype(float).mean() for f in frames]) > 0 or np.std(frames[0]) > 5


def test_rendered_input_video_matches_render_folder(run, tmp_path):
    p, store, _, scene = run
    out = tmp_path / "input.mp4"
    _cli(run, out, "--path", "input")
    meta, frames = _decode(out)
    assert meta["codec"] == "h264" and len(frames) == W.FRAMES
    art = artifact_of(p, store, "06_dynamic")
    for i in (0, 3, W.FRAMES - 1):
        ref = cv2.imread(str(art / "render" / f"{i:05d}.png"), cv2.IMREAD_COLOR)[:, :, ::-1]
        assert frames[i].shape == ref.shape
        assert _psnr(frames[i], ref) > 32  # H.264 at crf 18 of the very same image
        assert _psnr(frames[i], ref) > _psnr(frames[(i + 4) % W.FRAMES], ref) + 3  # and not of another frame


def test_time_moves_the_dynamic_layer_only(run):
    _, _, _, scene = run
    assert parse_times("3", scene, 4, "spiral") == [3 / (W.FRAMES - 1)] * 4
    V = scene.viewmats.numpy()[[2, 2]]
    dyn = list(render_views(scene, V, [0.0, 1.0], "dynamic"))
    st = list(render_views(scene, V, [0.0, 1.0], "static"))
    assert np.abs(dyn[0].astype(int) - dyn[1]).mean() > 0.5
    assert np.array_equal(st[0], st[1])


def test_paths_look_at_the_focus_point(run):
    _, _, _, scene = run
    V, reg, pts = scene.viewmats.numpy(), scene.registered.numpy(), scene.static.means.numpy()
    center, focus, dist = focus_point(V[reg], pts)
    up = -V[reg][:, 1, :3].mean(0)  # the input cameras' mean "up" (OpenCV y is down)
    for kind in ("orbit", "spiral"):
        P = camera_path(kind, V, reg, pts, 16)
        assert P.shape == (16, 4, 4)
        for T in P:
            np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
            assert np.linalg.det(T[:3, :3]) > 0.999  # a rotation, not a reflection
            assert T[1, :3] @ up < 0 and abs(T[0, :3] @ up) < 0.5  # image down is world down: not upside down
            c = -T[:3, :3].T @ T[:3, 3]
            f = T[:3, :3] @ focus + T[:3, 3]  # the focus point in camera coordinates
            assert f[2] > 0 and np.hypot(f[0], f[1]) < 1e-6 * max(1.0, f[2]), kind
        if kind == "orbit":
            r = [np.linalg.norm(-T[:3, :3].T @ T[:3, 3] - focus) for T in P]
            np.testing.assert_allclose(r, r[0], rtol=1e-6)
    # the spiral's first pose looks like the middle input camera (same side, same way up)
    S = camera_path("spiral", V, reg, pts, 16)[0]
    mid = V[reg][len(V[reg]) // 2]
    assert np.trace(S[:3, :3] @ mid[:3, :3].T) > 2.5  # within ~40 degrees
    P = camera_path("interp", V, reg, pts, 22)
    np.testing.assert_allclose(P[0], V[reg][0], atol=1e-6)
    np.testing.assert_allclose(P[-1], V[reg][-1], atol=1e-6)
    np.testing.assert_allclose(P[3], V[reg][1], atol=1e-6)  # 22 poses over 8 cameras: every 3rd is one
