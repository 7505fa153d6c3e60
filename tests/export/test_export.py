"""`dshgs export` on a pipeline of fake stages (tests/export_fakes.py) that write the
agreed artifact formats from a synthetic scene's ground truth with known errors: the
export layout is exact, files are the stages' own, summary counts and `dshgs eval` of the
export give the known figures, partial runs export what exists, the write is atomic."""
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

import export_fakes as F
from dshgs.errors import DshgsError
from dshgs.eval.score_export import evaluate
from dshgs.export import export
from dshgs.export.locate import artifact_of
from dshgs.mp4 import encode_video, ffmpeg_binary
from dshgs.pipeline import Store

LAYOUT = {"masks", "background", "foreground", "render", "cameras.json", "static.ply", "dynamic.npz",
          "colmap", "videos", "summary.json", "report.html"}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return F.world(tmp_path_factory)


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    return F.built(tmp_path_factory, "full")


def _frames(scene: Path) -> list[Path]:
    return sorted((scene / "frames").glob("*.png"))


def test_layout_is_exact_and_files_are_the_stages(full):
    p, store, out, scene = full
    assert {q.name for q in out.iterdir()} == LAYOUT
    names = [f"{i:05d}.png" for i in range(F.FRAMES)]
    for sub in ("masks", "background", "foreground", "render"):
        assert sorted(q.name for q in (out / sub).iterdir()) == names, sub
    assert {"cameras.bin", "images.bin", "points3D.bin"} <= {q.name for q in (out / "colmap").iterdir()}
    assert sorted(q.name for q in (out / "videos").iterdir()) == [
        "background.mp4", "foreground.mp4", "input.mp4", "novel_background.mp4", "novel_composite.mp4",
        "render.mp4"]
    a = {s: artifact_of(p, store, s) for s in ("03_classify", "04_sfm", "05_static", "06_dynamic")}
    same = [("masks/00002.png", a["03_classify"] / "masks/00002.png"),
            ("background/00004.png", a["06_dynamic"] / "background/00004.png"),
            ("foreground/00001.png", a["06_dynamic"] / "foreground/00001.png"),
            ("render/00000.png", a["06_dynamic"] / "render/00000.png"),
            ("cameras.json", a["04_sfm"] / "cameras.json"),
            ("static.ply", a["05_static"] / "static.ply"),
            ("dynamic.npz", a["06_dynamic"] / "dynamic.npz"),
            ("colmap/images.bin", a["04_sfm"] / "sparse/images.bin")]
    for rel, src in same:
        assert (out / rel).read_bytes() == src.read_bytes(), rel
    # every exported folder is readable by others (io.write_colmap's mkdtemp makes 0700)
    assert (out / "colmap").stat().st_mode & 0o055 == 0o055
    assert not list(out.parent.glob(f".{out.name}.*")), "temporary export folders left behind"


def test_summary_counts_and_stage_records(full):
    p, store, out, scene = full
    s = json.loads((out / "summary.json").read_text())
    assert s["counts"] == {"masks": 6, "instances": 4, "dynamic_objects": 2, "frames": 6,
                           "registered_frames": 5, "static_gaussians": F.N_STATIC,
                           "dynamic_gaussians": F.N_DYNAMIC, "psnr": 28.25, "psnr_static": 30.5,
                           "psnr_dynamic": 28.25}
    # the fake 04 writes an empty model: no COLMAP project / transforms.json to derive
    assert s["dataset"] == "fake" and s["missing"] == {"colmap/sparse/0": "04_sfm's model has no registered image"}
    assert s["exported"]["background"] == "06_dynamic/background"
    assert s["exported"]["render"] == "06_dynamic/render"
    for step in p.steps:
        rec = s["stages"][step.name]
        man = store.manifest(p.dataset, step.folder_name, step.key)
        assert rec["key"] == step.key and rec["cached"] is True
        assert rec["wall_seconds"] == man["wall_seconds"] and rec["peak_rss_mb"] == man["peak_rss_mb"] > 0
        assert rec["counts"] == man["result"]
    codec = "h264" if ffmpeg_binary() else "mp4v"
    assert {k: v["codec"] for k, v in s["videos"].items()} == dict.fromkeys(
        ["input", "render", "background", "foreground", "novel_composite", "novel_background"], codec)
    assert s["videos"]["novel_composite"]["frames"] == 16 and s["videos"]["novel_composite"]["path"] == "spiral"


def _psnr_of_offset(files: list[Path], k: int) -> float:
    """Mean per-frame PSNR of clip(img + k) against img, in float64 (what the fakes write)."""
    vals = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR).astype(np.float64)
        mse = np.mean((np.clip(img + k, 0, 255) - img) ** 2) / 255.0 ** 2
        vals.append(10 * np.log10(1 / mse))
    return float(np.mean(vals))


def test_dshgs_eval_on_the_export_gives_the_known_figures(full):
    p, store, out, scene = full
    res = evaluate(out, scene)
    assert res["masks"]["J"] == 1.0 and res["masks"]["F"] == 1.0 and res["masks"]["frames"] == 6
    assert res["foreground"]["J"] == 1.0 and res["foreground"]["frames"] == 6
    bg = _psnr_of_offset(sorted((scene / "background").glob("*.png")), F.BG_OFFSET)
    assert res["background"]["psnr"] == pytest.approx(bg, abs=1e-6)
    assert bg == pytest.approx(20 * np.log10(255 / F.BG_OFFSET), abs=0.05)  # nearly no clipping
    assert res["render"]["psnr"] == pytest.approx(_psnr_of_offset(_frames(scene), F.RENDER_OFFSET), abs=1e-6)
    pose = res["pose"]
    assert pose["registered"] == 5 and pose["frames"] == 6
    assert pose["rot_err_deg"] < 1e-6 and pose["ate"] < 1e-6
    assert res["counts"] == {"dynamic_objects": 2, "static_gaussians": F.N_STATIC, "dynamic_gaussians": F.N_DYNAMIC}


def _read_video(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    return frames


def test_videos_hold_every_frame_in_the_right_colours(full):
    p, store, out, scene = full
    src = _frames(scene)
    for name, files in (("input", src), ("render", sorted((out / "render").glob("*.png")))):
        dec = _read_video(out / "videos" / f"{name}.mp4")
        assert len(dec) == F.FRAMES, name
        assert dec[0].shape == (64, 96, 3)
        for i in (0, F.FRAMES - 1):  # a BGR/RGB swap would be off by far more than codec error
            ref = cv2.imread(str(files[i]), cv2.IMREAD_COLOR).astype(np.float64)
            assert np.abs(dec[i].astype(np.float64) - ref).mean() < 8, (name, i)
    fg = _read_video(out / "videos" / "foreground.mp4")
    rgba = cv2.imread(str(out / "foreground" / "00000.png"), cv2.IMREAD_UNCHANGED)
    transparent = rgba[..., 3] == 0
    assert transparent.mean() > 0.5 and np.abs(fg[0][transparent].astype(float) - 128).mean() < 6


@pytest.mark.parametrize("ffmpeg", ["system", "bundled", None])
def test_encode_video_odd_size(tmp_path, monkeypatch, ffmpeg):
    """H.264 through the system ffmpeg, through imageio-ffmpeg's binary when there is none
    on PATH, and OpenCV's mp4v when neither exists."""
    if ffmpeg == "system" and not shutil.which("ffmpeg"):
        pytest.skip("ffmpeg not on PATH (CI installs it with apt); the bundled binary is tested below")
    if ffmpeg == "bundled":
        pytest.importorskip("imageio_ffmpeg", reason="imageio-ffmpeg is a dependency (pip install -e .)")
        monkeypatch.setattr("dshgs.mp4.shutil.which", lambda name: None)
    if ffmpeg is None:
        monkeypatch.setattr("dshgs.mp4.ffmpeg_binary", lambda: None)
    rng = np.random.default_rng(0)
    files = []
    for i in range(3):
        img = np.zeros((21, 33, 3), np.uint8)
        img[:, :, i] = 200  # pure B, G, R frames: a channel swap cannot pass
        img += rng.integers(0, 20, img.shape, dtype=np.uint8)
        files.append(tmp_path / f"{i:05d}.png")
        cv2.imwrite(str(files[-1]), img)
    info = encode_video(files, tmp_path / "v.mp4", fps=5.0)
    assert info["codec"] == ("h264" if ffmpeg else "mp4v") and info["frames"] == 3
    dec = _read_video(tmp_path / "v.mp4")
    assert len(dec) == 3
    if ffmpeg:
        assert dec[0].shape[:2] == (22, 34)  # padded to even for yuv420p
    for i, img in enumerate(dec):
        centre = img[5:15, 8:24].reshape(-1, 3).mean(axis=0)
        assert int(np.argmax(centre)) == i and centre[i] > 150


def test_nothing_moves_exports_no_foreground_and_no_dynamic(world, tmp_path):
    root, scene, pipe = world
    store = Store(tmp_path / "art")
    p = F.run_fake(pipe, scene, store, sets=["06_dynamic.moving=false"])
    out = export(p, store, tmp_path / "out")
    assert {q.name for q in out.iterdir()} == LAYOUT - {"foreground", "dynamic.npz"}
    assert sorted(q.name for q in (out / "videos").iterdir()) == [
        "background.mp4", "input.mp4", "novel_background.mp4", "novel_composite.mp4", "render.mp4"]
    s = json.loads((out / "summary.json").read_text())
    assert s["counts"]["dynamic_gaussians"] == 0 and s["counts"]["static_gaussians"] == F.N_STATIC
    assert "wrote no foreground" in s["missing"]["foreground"]
    assert "Nothing moves" in (out / "report.html").read_text()


def test_until_classify_exports_masks_and_says_what_has_not_run(tmp_path_factory):
    p, store, out, scene = F.built(tmp_path_factory, "partial")
    assert {q.name for q in out.iterdir()} == {"masks", "videos", "summary.json", "report.html"}
    assert [q.name for q in (out / "videos").iterdir()] == ["input.mp4"]
    s = json.loads((out / "summary.json").read_text())
    c = s["counts"]
    assert (c["masks"], c["dynamic_objects"], c["instances"]) == (6, 2, 4)
    assert c["registered_frames"] is None and c["static_gaussians"] is None and c["psnr"] is None
    assert c["dynamic_gaussians"] is None  # 06 has not run: unknown, not 0
    assert s["missing"]["cameras.json"].startswith("stage 05_static has not run")  # 05 refines them
    assert "stage 04_sfm has not run" in s["missing"]["cameras.json"]
    assert s["stages"]["05_static"]["cached"] is False and s["stages"]["05_static"]["wall_seconds"] is None
    html = (out / "report.html").read_text()
    for stage in ("04_sfm", "05_static", "06_dynamic"):
        assert f"stage {stage} has not run" in html
    res = evaluate(out, scene)
    assert res["masks"]["J"] == 1.0 and res["render"]["psnr"] is None and res["pose"]["registered"] == 0


def test_until_static_takes_background_and_render_from_05(world, tmp_path):
    root, scene, pipe = world
    store = Store(tmp_path / "art")
    p = F.run_fake(pipe, scene, store, until="05_static")
    out = export(p, store, tmp_path / "out", report=False)
    assert {q.name for q in out.iterdir()} == LAYOUT - {"foreground", "dynamic.npz", "report.html"}
    renders = artifact_of(p, store, "05_static") / "render"
    for sub in ("background", "render"):
        assert (out / sub / "00003.png").read_bytes() == (renders / "00003.png").read_bytes()
    s = json.loads((out / "summary.json").read_text())
    assert s["exported"]["background"] == "05_static/render"
    assert s["counts"]["psnr"] == 30.5 and s["counts"]["dynamic_gaussians"] is None
    res = evaluate(out, scene)
    bg = _psnr_of_offset(sorted((scene / "background").glob("*.png")), F.STATIC_OFFSET)
    assert res["background"]["psnr"] == pytest.approx(bg, abs=1e-6)


def test_nothing_run_is_an_error(world, tmp_path):
    root, scene, pipe = world
    store = Store(tmp_path / "art")
    p = F.plan_only(pipe, scene, store)
    with pytest.raises(DshgsError, match="nothing has run yet"):
        export(p, store, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_export_replaces_atomically_and_keeps_the_old_on_failure(full, tmp_path, monkeypatch):
    p, store, _, scene = full
    out = tmp_path / "out"
    out.mkdir()
    (out / "stale.txt").write_text("old export")
    export(p, store, out, report=False)
    assert not (out / "stale.txt").exists() and (out / "summary.json").is_file()
    assert not (out / "report.html").exists()
    before = (out / "summary.json").read_bytes()

    def boom(*a, **k):
        raise RuntimeError("report exploded")

    monkeypatch.setattr("dshgs.export.report.write_report", boom)
    with pytest.raises(RuntimeError, match="report exploded"):
        export(p, store, out)
    assert (out / "summary.json").read_bytes() == before  # the old export is untouched
    assert sorted(q.name for q in tmp_path.iterdir()) == ["out"]  # no temporary folder left
    (tmp_path / "file").write_text("")
    with pytest.raises(DshgsError, match="not a folder"):
        export(p, store, tmp_path / "file")


def test_cli_export_by_name(full, tmp_path, capsys):
    from dshgs.cli import main

    p, store, _, scene = full
    rc = main(["export", "fake", "--out", str(tmp_path / "cli"), "--artifacts", str(store.root),
               "--config", str(p.pipeline.path)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert f"report: {(tmp_path / 'cli' / 'report.html').resolve()}" in printed
    assert {q.name for q in (tmp_path / "cli").iterdir()} == LAYOUT
    # the fake stages write no 04 masks and no 05 cameras.json: said, with what stands in
    assert "  masks from 03_classify/masks: stage 04_sfm wrote no masks" in printed
    assert "  cameras.json from 04_sfm/cameras.json: stage 05_static wrote no cameras.json" in printed


def test_cli_export_says_what_is_missing_and_what_stands_in(tmp_path_factory, tmp_path, capsys):
    """A run stopped after 03: the CLI names each item not exported and why, and that the
    masks are 03's, standing in for 04's final masks."""
    from dshgs.cli import main

    p, store, _, _ = F.built(tmp_path_factory, "partial")
    rc = main(["export", "fake", "--out", str(tmp_path / "cli"), "--artifacts", str(store.root),
               "--config", str(p.pipeline.path)])
    assert rc == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(ln.startswith("  not exported: cameras.json: stage 05_static has not run") for ln in lines), lines
    assert any(ln.startswith("  not exported: static.ply: stage 05_static has not run") for ln in lines), lines
    assert any(ln.startswith("  masks from 03_classify/masks: stage 04_sfm has not run") for ln in lines), lines


def test_exported_cameras_keep_the_layouts_null_for_frames_sfm_did_not_register(tmp_path):
    """04 gives a frame SfM could not register an interpolated pose (to render from); the
    export layout says such a frame has world_to_camera null, so the guess moves beside it."""
    from dshgs import io
    from dshgs.export import write_export_cameras

    T = [np.eye(4).tolist() for _ in range(3)]
    T[1][0][3] = 0.5
    src = {"width": 8, "height": 6, "K": np.eye(3).tolist(), "frames": [
        {"file": "frames/00000.png", "world_to_camera": T[0], "pose_source": "sfm"},
        {"file": "frames/00001.png", "world_to_camera": T[1], "pose_source": "interpolated"},
        {"file": "frames/00002.png", "world_to_camera": T[2], "pose_source": "registered"},
        {"file": "frames/00003.png", "world_to_camera": None}]}
    io.write_json(tmp_path / "in.json", src)
    write_export_cameras(tmp_path / "in.json", tmp_path / "cameras.json")
    got = json.loads((tmp_path / "cameras.json").read_text())["frames"]
    assert [f["world_to_camera"] is None for f in got] == [False, True, False, True]
    assert got[1]["interpolated_world_to_camera"] == T[1] and got[1]["pose_source"] == "interpolated"
    assert got[2]["world_to_camera"] == T[2] and "interpolated_world_to_camera" not in got[2]


def test_cli_export_web_and_spz(full, tmp_path, capsys):
    """--format spz adds static.spz; --web WEBDIR then writes the viewer folder, or (the fake
    06 writes an undocumented dynamic.npz, exported as it is) says in one line why not."""
    from dshgs.cli import main

    p, store, _, _ = full
    rc = main(["export", "fake", "--out", str(tmp_path / "cli"), "--artifacts", str(store.root),
               "--config", str(p.pipeline.path), "--web", str(tmp_path / "web"), "--format", "spz"])
    err = capsys.readouterr().err.strip().splitlines()
    assert (tmp_path / "cli" / "static.spz").is_file()
    assert rc == 1 and len(err) == 1 and "dynamic.npz: not the documented world-unit file" in err[0], err
    (tmp_path / "cli" / "dynamic.npz").unlink()
    from dshgs.export.web import write_web

    assert write_web(tmp_path / "cli", tmp_path / "web")["dynamic"] == 0
    assert sorted(q.name for q in (tmp_path / "web").iterdir()) == ["index.html", "scene.js", "viewer.js"]
