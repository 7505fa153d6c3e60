"""Bad input through `dshgs run` (the real pipeline.yaml): every case ends in one line
`dshgs run: error: ...` naming the file or key and the fix, exit status 1, and nothing
complete in the artifact store; odd but valid images are accepted and converted.

The CLI runs in-process (dshgs.cli.main) for speed; tests/pipeline/test_cli.py checks the same
one-line contract in a subprocess."""
from __future__ import annotations

import errno
import os
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from reliability_helpers import (PIPELINE, assert_no_complete_artifact, assert_one_line_error, check_store,
                                 cli, complete_artifacts, is_root, pipeline_copy, remount, tmpfs,
                                 write_frames)


def run(capsys, source, art, *extra, config=PIPELINE):
    return cli(capsys, "run", source, "--config", config, "--artifacts", art, "--no-progress", *extra)


def ingested_frames(art: Path) -> list[np.ndarray]:
    """The frames of the one complete source artifact, as stored (cv2 IMREAD_UNCHANGED)."""
    arts = [k for k in complete_artifacts(art) if k[1] == "00_source"]
    assert len(arts) == 1, arts
    d = art.joinpath(*arts[0]) / "frames"
    return [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in sorted(d.glob("*.png"))]


# --------------------------------------------------------------------------- sources

def _empty(tmp):
    (tmp / "src").mkdir()
    return tmp / "src", ["src", "no .png/.jpg/.exr/.tif frames"]


def _one_frame(tmp):
    write_frames(tmp / "src", n=1)
    return tmp / "src", ["only 1 frame", "at least 2 frames"]


def _single_image_file(tmp):
    write_frames(tmp / "src", n=1)
    return tmp / "src" / "00000.png", ["00000.png", "single image", "folder of frames"]


def _garbage_image(tmp):
    write_frames(tmp / "src", n=3)
    (tmp / "src" / "00001.png").write_bytes(b"this is not a PNG")
    return tmp / "src", ["00001.png", "cannot be decoded", "re-export"]


def _empty_image(tmp):
    write_frames(tmp / "src", n=3)
    (tmp / "src" / "00001.png").write_bytes(b"")
    return tmp / "src", ["00001.png", "empty", "re-export or remove"]


def _truncated_png(tmp):
    write_frames(tmp / "src", n=3)
    f = tmp / "src" / "00001.png"
    f.write_bytes(f.read_bytes()[:-200])  # the header survives: only the end marker tells
    return tmp / "src", ["00001.png", "truncated", "re-export"]


def _truncated_jpeg(tmp):
    write_frames(tmp / "src", n=3, shape=(48, 64, 3), ext=".jpg")
    f = tmp / "src" / "00002.jpg"
    f.write_bytes(f.read_bytes()[: len(f.read_bytes()) // 2])
    return tmp / "src", ["00002.jpg", "truncated", "re-export"]


def _unreadable_permissions(tmp):
    if is_root():
        pytest.skip("running as root: file permissions do not stop root from reading")
    write_frames(tmp / "src", n=3)
    (tmp / "src" / "00001.png").chmod(0)
    return tmp / "src", ["00001.png", "permissions"]


def _mixed_resolutions(tmp):
    write_frames(tmp / "src", n=3)
    write_frames(tmp / "other", n=1, shape=(30, 40, 3))
    os.replace(tmp / "other" / "00000.png", tmp / "src" / "00002.png")
    return tmp / "src", ["00002.png", "40x30", "32x24", "one resolution"]


def _video_zero_frames(tmp):
    w = cv2.VideoWriter(str(tmp / "zero.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, (32, 24))
    w.release()  # a container with no frame in it
    assert (tmp / "zero.mp4").exists()
    return tmp / "zero.mp4", ["zero.mp4", "ffmpeg -i IN"]


def _video_garbage(tmp):
    (tmp / "clip.mp4").write_bytes(os.urandom(2000))
    return tmp / "clip.mp4", ["clip.mp4", "ffmpeg -i IN"]


def _missing_path(tmp):
    return tmp / "does-not-exist", ["does-not-exist", "no such file or folder"]


def _truncated_exr(tmp):
    from dshgs import io

    (tmp / "src").mkdir()
    for i in range(3):
        io.write_exr(tmp / "src" / f"{i:05d}.exr", {c: np.full((48, 64), 0.2 * i, np.float32) for c in "RGB"})
    data = (tmp / "src" / "00001.exr").read_bytes()
    (tmp / "src" / "00001.exr").write_bytes(data[: len(data) * 2 // 3])
    return tmp / "src", ["00001.exr", "truncated"]


SOURCE_CASES = [_empty, _one_frame, _single_image_file, _garbage_image, _empty_image, _truncated_png,
                _truncated_jpeg, _unreadable_permissions, _mixed_resolutions, _video_zero_frames,
                _video_garbage, _missing_path, _truncated_exr]


@pytest.mark.parametrize("make", SOURCE_CASES, ids=[f.__name__[1:] for f in SOURCE_CASES])
def test_bad_source_is_one_line_and_writes_nothing(tmp_path, capsys, make):
    source, needles = make(tmp_path)
    art = tmp_path / "art"
    assert_one_line_error(run(capsys, source, art), *needles)
    assert not art.exists(), "a bad source must be refused before anything is written to the store"


def test_bad_frame_deep_inside_is_refused_at_plan_time(tmp_path, capsys):
    """A truncated frame among many (the last one) is found when the source opens, not
    half-way through ingestion."""
    src, _ = write_frames(tmp_path / "src", n=12)
    f = src / "00011.png"
    f.write_bytes(f.read_bytes()[:-30])
    art = tmp_path / "art"
    assert_one_line_error(run(capsys, src, art, "--until", "source"), "00011.png", "truncated")
    assert not art.exists()


def test_grayscale_rgba_and_16bit_frames_are_converted_on_ingest(tmp_path, capsys):
    """Accepted and converted: gray -> 3 equal channels, RGBA -> alpha dropped, 16-bit ->
    round(x / 257), every ingested frame uint8 [H,W,3] with the expected values."""
    _, gray = write_frames(tmp_path / "gray", shape=(24, 32))
    _, rgba = write_frames(tmp_path / "rgba", shape=(24, 32, 4), seed=1)
    _, deep = write_frames(tmp_path / "deep", dtype=np.uint16, seed=2)
    _, deep_gray = write_frames(tmp_path / "deepgray", shape=(24, 32), dtype=np.uint16, seed=3)
    expected = {
        "gray": [np.repeat(g[:, :, None], 3, axis=2) for g in gray],
        "rgba": [a[:, :, :3] for a in rgba],  # both BGR(A) as cv2 writes and reads
        "deep": [np.round(d / 257.0).astype(np.uint8) for d in deep],
        "deepgray": [np.repeat(np.round(d / 257.0).astype(np.uint8)[:, :, None], 3, axis=2) for d in deep_gray],
    }
    for name, want in expected.items():
        art = tmp_path / f"art-{name}"
        rc, out, lines = run(capsys, tmp_path / name, art, "--until", "source")
        assert rc == 0, lines
        got = ingested_frames(art)
        assert len(got) == len(want)
        for g, w in zip(got, want):
            assert g.dtype == np.uint8 and g.shape == (24, 32, 3), (name, g.dtype, g.shape)
            np.testing.assert_array_equal(g, w, err_msg=name)
        assert check_store(art) == []


def test_mixed_channel_counts_are_accepted(tmp_path, capsys):
    """A gray frame among colour ones is converted like the rest (same size)."""
    src, imgs = write_frames(tmp_path / "src", n=3)
    g = cv2.cvtColor(imgs[1], cv2.COLOR_BGR2GRAY)
    cv2.imwrite(str(src / "00001.png"), g)
    art = tmp_path / "art"
    rc, _, lines = run(capsys, src, art, "--until", "source")
    assert rc == 0, lines
    got = ingested_frames(art)
    np.testing.assert_array_equal(got[0], imgs[0])
    np.testing.assert_array_equal(got[1], np.repeat(g[:, :, None], 3, axis=2))


# --------------------------------------------------------------------------- pipeline.yaml

def _sub(old, new):
    def edit(text):
        assert old in text, f"pipeline.yaml no longer contains {old!r}: update this test"
        return text.replace(old, new, 1)
    return edit


# pipeline.yaml holds overrides only: a case adds a params block under a stage's needs line
S01 = "  01_sam2:\n    needs: [source]\n"
S03 = "  03_classify:\n    needs: [source, 01_sam2, 02_roma]\n"
CONFIG_CASES = {
    "unknown_stage": (lambda t: t.replace("\nprofiles:", "\n  07_nope:\n    needs: [source]\n\nprofiles:", 1),
                      ["07_nope", "stage.py", "create it or remove the stage"]),
    "unknown_stage_in_profile": (_sub("paper:                # the paper's settings (§3.1, §3.3)\n",
                                      "paper:\n    09_ghost: {points_per_side: 64}\n"),
                                 ["09_ghost", "unknown stage", "known:"]),
    "unknown_top_key": (lambda t: t + "\nstagse: {}\n", ["stagse", "unknown key", "allowed:"]),
    "unknown_stage_key": (_sub("    resources: {cpus: 2, mem_gb: 4, gpus: 0, timeout_min: 30}",
                               "    resources: {cpus: 2, mem_gb: 4, gpus: 0, timeout_min: 30}\n    colour: red"),
                          ["colour", "unknown key", "stages.03_classify"]),
    "unknown_resource": (_sub("timeout_min: 30}", "timeout_minutes: 30}"), ["timeout_minutes", "allowed:"]),
    "unknown_param": (_sub(S01, S01 + "    params: {points_per_sid: 16}\n"),
                      ["points_per_sid", "unknown param", "points_per_side"]),
    "wrong_type_int": (_sub(S01, S01 + "    params: {points_per_side: many}\n"),
                       ["points_per_side", "must be int", "'many'"]),
    "wrong_type_float": (_sub(S03, S03 + "    params: {tau_ratio: low}\n"), ["tau_ratio", "must be float"]),
    "wrong_type_bool_for_int": (_sub(S01, S01 + "    params: {points_per_side: true}\n"),
                                ["points_per_side", "must be int"]),
    "wrong_type_source": (_sub("max_side: 480", "max_side: big"), ["source.max_side", "must be"]),
    "needs_mismatch": (_sub("needs: [source, 01_sam2, 02_roma]", "needs: [source, 01_sam2]"),
                       ["03_classify", "INPUTS", "make them agree"]),
    "needs_unknown": (_sub("needs: [source, 03_classify, 04_sfm]", "needs: [source, 03_clasify, 04_sfm]"),
                      ["03_clasify", "not a stage declared before it"]),
    "not_yaml": (lambda t: t + "\n  : : [unclosed\n", ["not valid YAML", "line"]),
    "not_a_mapping": (lambda t: "- just\n- a list\n", ["must be a mapping"]),
    "bad_dataset": (lambda t: t + "  broken: {description: no path}\n", ["datasets.broken", "path"]),
}


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
def test_bad_pipeline_yaml_is_one_line_naming_the_key(tmp_path, capsys, case):
    edit, needles = CONFIG_CASES[case]
    cfg = pipeline_copy(tmp_path, edit)
    src, _ = write_frames(tmp_path / "src")
    art = tmp_path / "art"
    line = assert_one_line_error(run(capsys, src, art, config=cfg), *needles)
    assert "pipeline.yaml" in line or "--set" in line, line  # names the file
    assert not art.exists()


def test_missing_pipeline_yaml(tmp_path, capsys):
    src, _ = write_frames(tmp_path / "src")
    assert_one_line_error(run(capsys, src, tmp_path / "art", config=tmp_path / "nope.yaml"),
                          "nope.yaml", "--config")
    assert not (tmp_path / "art").exists()


# --------------------------------------------------------------------------- --set and names

SET_CASES = {
    "param_missing": (["--set", "classify.tau_densty=0.1"], ["tau_densty", "03_classify has no param", "tau_density"]),
    "stage_missing": (["--set", "clasify.tau_density=0.1"], ["clasify", "unknown stage", "03_classify"]),
    "source_option_missing": (["--set", "source.fps=3"], ["fps", "source has no param"]),
    "malformed": (["--set", "tau_density"], ["tau_density", "STAGE.KEY=VALUE"]),
    "wrong_type": (["--set", "sam2.points_per_side=lots"], ["01_sam2.points_per_side", "must be int"]),
    "source_range": (["--set", "source.stride=0"], ["source.stride", ">= 1"]),
    "source_end_before_start": (["--set", "source.start=2", "--set", "source.end=1"], ["source.end", "source.start"]),
    "unknown_profile": (["--profile", "fast"], ["fast", "unknown profile", "cpu"]),
    "name_escapes": (["--name", "../x"], ["../x", "not allowed", "--name"]),
    "name_absolute": (["--name", "/tmp/x"], ["/tmp/x", "not allowed"]),
    "name_hidden": (["--name", ".x"], ["'.x'", "not allowed"]),
    "until_unknown": (["--until", "07_render"], ["07_render", "unknown stage"]),
    "device_bad": (["--device", "tpu"], ["tpu", "auto, cpu or cuda"]),
}


@pytest.mark.parametrize("case", sorted(SET_CASES))
def test_bad_set_and_names_are_one_line(tmp_path, capsys, case):
    extra, needles = SET_CASES[case]
    src, _ = write_frames(tmp_path / "src")
    art = tmp_path / "art"
    assert_one_line_error(run(capsys, src, art, *extra), *needles)
    assert not art.exists()


def test_nothing_escapes_the_artifacts_folder(tmp_path, capsys):
    """Even a name that the check let through could not leave the store: every path the
    store builds for a (dataset, stage, key) stays under its root."""
    from dshgs.errors import DshgsError
    from dshgs.pipeline import Store

    store = Store(tmp_path / "art")
    for bad in ["..", "../x", "a/../../b", "x/y", "", ".", "a\x00b", "-rf", "~root"]:
        with pytest.raises(DshgsError):
            store.stage_dir(bad, "01_sam2")
    ok = store.artifact("a.b-c_D9", "01_sam2", "k")
    assert (tmp_path / "art").resolve() in ok.resolve().parents


@pytest.mark.parametrize("bad", ["classify.tau_density=-0.5", "classify.tau_density=0", "classify.tau_ratio=1.5",
                                 "03_classify.tau_ratio=-1"])
def test_tau_out_of_range_is_refused_when_params_resolve(tmp_path, capsys, bad):
    """03_classify's check_params runs in resolve(): refused even for --dry-run."""
    src, _ = write_frames(tmp_path / "src")
    art = tmp_path / "art"
    key = bad.split(".", 1)[1].split("=")[0]
    assert_one_line_error(run(capsys, src, art, "--set", bad, "--dry-run"), key, "out of range", "--set")
    assert not art.exists()


def test_tau_out_of_range_in_pipeline_yaml_names_it(tmp_path, capsys):
    cfg = pipeline_copy(tmp_path, _sub(S03, S03 + "    params: {tau_density: 1.5}\n"))
    src, _ = write_frames(tmp_path / "src")
    assert_one_line_error(run(capsys, src, tmp_path / "art", config=cfg), "tau_density", "out of range")
    assert not (tmp_path / "art").exists()


def test_check_params_hook_runs_during_resolve(tmp_path, capsys):
    """The hook itself (what 03_classify should use): a stage's check_params rejects a
    value in range of its type during resolve(), before anything is written."""
    stages = tmp_path / "cfg" / "stages" / "01_pos"
    stages.mkdir(parents=True)
    (stages / "stage.py").write_text(
        "from dshgs.errors import DshgsError\nVERSION = 1\nINPUTS = ['source']\nOUTPUTS = []\n"
        "PARAMS = {'tau': 0.5}\n"
        "def check_params(p):\n"
        "    if not 0.0 <= p['tau'] <= 1.0:\n"
        "        raise DshgsError(f\"01_pos.tau={p['tau']} must be in [0, 1]; e.g. --set pos.tau=0.3\")\n"
        "def run(ctx):\n    return {}\n")
    cfg = tmp_path / "cfg" / "pipeline.yaml"
    cfg.write_text("version: 1\nstages:\n  01_pos:\n    needs: [source]\n")
    src, _ = write_frames(tmp_path / "src")
    art = tmp_path / "art"
    assert_one_line_error(run(capsys, src, art, "--set", "pos.tau=2", config=cfg), "01_pos.tau=2.0", "[0, 1]")
    assert not art.exists()
    rc, _, lines = run(capsys, src, art, "--set", "pos.tau=1", config=cfg)
    assert rc == 0, lines


# --------------------------------------------------------------------------- the store

def test_artifacts_path_is_a_file(tmp_path, capsys):
    src, _ = write_frames(tmp_path / "src")
    art = tmp_path / "art"
    art.write_text("not a folder")
    assert_one_line_error(run(capsys, src, art), "art", "not writable", "--artifacts")
    assert art.read_text() == "not a folder"


def test_read_only_artifacts_folder(tmp_path, capsys):
    """Read-only by permissions (non-root), or a read-only mount (root, where chmod does
    not stop writes); skipped with the reason when neither can be made."""
    src, _ = write_frames(tmp_path / "src")
    art = tmp_path / "art"
    if not is_root():
        art.mkdir()
        art.chmod(0o555)
        try:
            assert_one_line_error(run(capsys, src, art), "art", "not writable", "--artifacts")
            assert list(art.iterdir()) == []
        finally:
            art.chmod(0o755)
        return
    with tmpfs(art, "4m", readonly=True) as mnt:
        if mnt is None:
            pytest.skip("running as root (chmod does not stop root) and cannot mount a read-only tmpfs here")
        assert_one_line_error(run(capsys, src, art), "art", "not writable", "Read-only file system")
        assert list(art.iterdir()) == []


def test_store_turning_read_only_keeps_what_was_done(tmp_path, capsys):
    """A store that was writable (a finished source) and is read-only now: the next stage
    is refused with one line and the finished artifact stays sound."""
    if not is_root():
        pytest.skip("needs root to remount a tmpfs read-only")
    src, _ = write_frames(tmp_path / "src", shape=(48, 64, 3))
    art = tmp_path / "art"
    with tmpfs(art, "4m") as mnt:
        if mnt is None:
            pytest.skip("cannot mount a tmpfs here")
        rc, _, lines = run(capsys, src, art, "--until", "source")
        assert rc == 0, lines
        before = complete_artifacts(art)
        remount(art, "ro")
        assert_one_line_error(run(capsys, src, art, "--until", "sam2"), "not writable")
        assert complete_artifacts(art) == before and check_store(art) == []


def _tmpfs_or_skip(stack, path, size):
    mnt = stack.enter_context(tmpfs(path, size))
    if mnt is None:
        pytest.skip("cannot mount a tmpfs here (needs root); the ENOSPC injection test covers this")
    return mnt


def test_full_disk_during_ingest_then_resume(tmp_path, capsys):
    """A 32 KiB tmpfs fills while the frames are ingested: one line, nothing complete;
    after making room the same command finishes with exactly the frames of a run that
    never saw a full disk."""
    import contextlib

    src, _ = write_frames(tmp_path / "src", n=6, shape=(48, 64, 3))
    ref = tmp_path / "ref"
    rc, _, lines = run(capsys, src, ref, "--until", "source")
    assert rc == 0, lines
    art = tmp_path / "art"
    with contextlib.ExitStack() as stack:
        _tmpfs_or_skip(stack, art, "32k")
        assert_one_line_error(run(capsys, src, art, "--until", "source"), "no space left on device", "--artifacts")
        assert_no_complete_artifact(art)
        remount(art, "size=8m")
        rc, _, lines = run(capsys, src, art, "--until", "source")
        assert rc == 0, lines
        assert check_store(art) == []
        got, want = ingested_frames(art), ingested_frames(ref)
        assert len(got) == 6 and all(np.array_equal(a, b) for a, b in zip(got, want))


@pytest.mark.parametrize("room_kib", [0, 4, 8])
def test_full_disk_during_a_stage_writing_exr(tmp_path, capsys, room_kib):
    """The disk fills as 01_sam2 starts (0: no room for latest.json; 4: none for log.txt
    after its first line, where logging used to print tracebacks) or inside it (8: the EXR id
    maps, whose OpenEXR error is a RuntimeError): one line that says what to do, and the
    finished source stays sound."""
    import contextlib

    from dshgs.synth import generate

    scene = generate("tripod", tmp_path / "scene", frames=4, size=(64, 36), progress=False)
    art = tmp_path / "art"
    with contextlib.ExitStack() as stack:
        _tmpfs_or_skip(stack, art, "8m")
        rc, _, lines = run(capsys, scene, art, "--until", "source")
        assert rc == 0, lines
        used = int(subprocess.run(["du", "-sk", str(art)], capture_output=True, text=True).stdout.split()[0])
        remount(art, f"size={used + room_kib}k")
        before = complete_artifacts(art)
        assert_one_line_error(run(capsys, scene, art, "--until", "sam2"), "latest.json" if room_kib == 0 else "01_sam2",
                              "no space left", "--artifacts")
        assert complete_artifacts(art) == before and check_store(art) == []
        remount(art, "size=8m")
        rc, _, lines = run(capsys, scene, art, "--until", "sam2")
        assert rc == 0, lines
        assert check_store(art) == [] and any(k[1] == "01_sam2" for k in complete_artifacts(art))


@pytest.mark.parametrize("after_writes", [0, 2, 5])
def test_injected_enospc_mid_write(tmp_path, capsys, monkeypatch, after_writes):
    """Where no tmpfs can be mounted (and everywhere else too): every atomic write fails
    with ENOSPC after `after_writes` successful ones."""
    import pathlib

    src, _ = write_frames(tmp_path / "src", n=6)
    art = tmp_path / "art"
    real = pathlib.Path.write_bytes
    calls = {"n": 0}

    def full(self, data):  # writes half, then the disk is full
        calls["n"] += 1
        if calls["n"] > after_writes:
            real(self, data[: len(data) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self))
        return real(self, data)

    monkeypatch.setattr(pathlib.Path, "write_bytes", full)
    assert_one_line_error(run(capsys, src, art, "--until", "source"), "no space left on device")
    monkeypatch.setattr(pathlib.Path, "write_bytes", real)
    assert calls["n"] == after_writes + 1
    assert_no_complete_artifact(art)
    assert not [p for p in art.rglob("*.tmp*")], "a failed atomic write leaves no temporary file"
    rc, _, lines = run(capsys, src, art, "--until", "source")
    assert rc == 0, lines
    assert check_store(art) == [] and len(complete_artifacts(art)) == 1


# --------------------------------------------------------------------------- EXR and models

def test_nan_and_inf_in_an_exr_are_refused_naming_file_and_channel(tmp_path):
    from dshgs import io
    from dshgs.errors import DshgsError

    depth = np.ones((6, 8), np.float32)
    for bad in (np.nan, np.inf, -np.inf):
        d = depth.copy()
        d[2, 3] = bad
        f = tmp_path / f"depth_{bad}.exr"
        io.write_exr(f, {"Z": d, "id": np.zeros((6, 8), np.uint32)})
        with pytest.raises(DshgsError, match=r"depth_.*exr channel 'Z' holds 1 NaN/Inf") as e:
            io.check_finite(io.read_exr(f), f)
        assert "\n" not in str(e.value)
    half = np.full((6, 8), np.nan, np.float16)
    io.write_exr(tmp_path / "h.exr", {"a": half})
    with pytest.raises(DshgsError, match="holds 48 NaN/Inf"):
        io.check_finite(io.read_exr(tmp_path / "h.exr"), tmp_path / "h.exr")
    ok = io.read_exr(tmp_path / "depth_nan.exr")
    ok["Z"] = depth
    assert io.check_finite(ok, "x") is ok


def test_nan_in_an_id_map_exr_is_refused_by_the_reader(tmp_path):
    from dshgs import io
    from dshgs.artifacts import read_id_maps
    from dshgs.errors import DshgsError

    ids = np.ones((6, 8), np.float32)
    ids[0, 0] = np.nan
    io.write_exr(tmp_path / "masks" / "00000.exr", {"id": ids})
    with pytest.raises(DshgsError, match="00000.exr"):
        read_id_maps(tmp_path)


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    from dshgs.synth import generate

    return generate("tripod", tmp_path_factory.mktemp("scene") / "s", frames=3, size=(48, 32), progress=False)


def _onnx_identity(path: Path) -> Path:
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3])
    model = helper.make_model(helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y]))
    onnx.save(model, str(path))
    return path


@pytest.mark.parametrize("model", ["junk", "empty", "missing", "wrong_graph"])
def test_invalid_onnx_model_file(tmp_path, capsys, tiny_scene, model):
    f = tmp_path / f"{model}.onnx"
    if model == "junk":
        f.write_bytes(os.urandom(3000))
    elif model == "empty":
        f.write_bytes(b"")
    elif model == "wrong_graph":
        _onnx_identity(f)
    art = tmp_path / "art"
    line = assert_one_line_error(
        run(capsys, tiny_scene, art, "--until", "sam2", "--set", "sam2.backend=sam2-onnx",
            "--set", f"sam2.onnx_encoder={f}", "--set", f"sam2.onnx_decoder={f}"),
        f"{model}.onnx", "01_sam2.onnx_encoder")
    assert "export" in line, line  # the fix: how to make a valid one
    assert_no_complete_artifact(art, stage="01_sam2")


def test_backend_without_weights_is_one_line(tmp_path, capsys, tiny_scene):
    art = tmp_path / "art"
    f = tmp_path / "sam2.pt"
    f.write_bytes(os.urandom(100))
    rc, _, lines = run(capsys, tiny_scene, art, "--until", "sam2", "--set", "sam2.backend=sam2",
                       "--set", f"sam2.sam2_checkpoint={f}")
    assert rc == 1 and len(lines) == 1 and lines[0].startswith("dshgs run: error: "), lines
    assert "Traceback" not in lines[0]
    assert_no_complete_artifact(art, stage="01_sam2")


def test_errors_survive_a_real_subprocess(tmp_path):
    """The same contract outside pytest's capture: exit 1, one stderr line, no traceback."""
    from reliability_helpers import cli_subprocess

    src, _ = write_frames(tmp_path / "src", n=3)
    f = src / "00001.png"
    f.write_bytes(f.read_bytes()[:-100])
    r = cli_subprocess("run", src, "--config", PIPELINE, "--artifacts", tmp_path / "art")
    lines = [x for x in r.stderr.splitlines() if not x.startswith("[dshgs]")]
    assert r.returncode == 1 and len(lines) == 1 and "00001.png" in lines[0] and "Traceback" not in r.stderr
    assert not (tmp_path / "art").exists()
