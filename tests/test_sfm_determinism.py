"""Stage 04 is reproducible: with `deterministic` (the default for short clips) two runs on
the same input give byte-identical `sparse/` and `registration.json`, and image ids follow
the frame order, whatever else the machine is doing."""
from __future__ import annotations

import hashlib

import pycolmap

from dshgs import io, synth
from dshgs.stage import Context
from stage_module import stage_module

FRAMES = 10


def _digests(folder):
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_two_deterministic_runs_write_identical_models(tmp_path):
    scene = synth.generate("courtyard", tmp_path / "scene", frames=FRAMES, size=(256, 144), seed=3, progress=False)
    src = tmp_path / "source"
    (src / "frames").mkdir(parents=True)
    for k, f in enumerate(sorted((scene / "frames").glob("*.png"))):
        (src / "frames" / f"{k:05d}.png").symlink_to(f)
    gt = io.read_json(scene / "cameras.json")
    io.write_json(src / "camera.json", {"width": 256, "height": 144, "fps": 10, "K": gt["K"],
                                        "K_source": "guess", "world_to_camera": None})
    stage = stage_module("04_sfm")
    assert stage.PARAMS["deterministic"] == "auto"
    runs = []
    for r in range(2):
        out = tmp_path / f"out{r}"
        # 2 threads asked for: deterministic mode must override them
        counts = stage.run(Context(out=out, inputs={"source": src},
                                   params={**stage.PARAMS, "num_threads": 2}, show_progress=False))
        assert counts["deterministic"] is True and counts["registered"] >= FRAMES - 1
        runs.append(out)
    a, b = _digests(runs[0] / "sparse"), _digests(runs[1] / "sparse")
    assert {"cameras.bin", "images.bin", "points3D.bin"} <= set(a)
    assert a == b
    assert (runs[0] / "registration.json").read_bytes() == (runs[1] / "registration.json").read_bytes()
    reg = io.read_json(runs[0] / "registration.json")
    assert reg["determinism"] == {"deterministic": True, "num_threads": 1, "seed": 0,
                                  "why": f"auto: {FRAMES} frames <= 150"}
    rec = pycolmap.Reconstruction(str(runs[0] / "sparse"))
    by_id = [rec.images[i].name for i in sorted(rec.images)]
    assert by_id == sorted(by_id)   # ids in frame order, not in thread-completion order


def test_deterministic_off_uses_the_threads_and_says_so():
    from dshgs.sfm.pipeline import check_params, resolve_determinism

    p = check_params({"deterministic": "off", "num_threads": 2})
    rec = resolve_determinism(p, 20)
    assert rec == {"deterministic": False, "num_threads": 2, "seed": 0, "why": "deterministic=off"}
    p = check_params({"num_threads": 2})
    assert resolve_determinism(p, 151)["deterministic"] is False and p["num_threads"] == 2
    p = check_params({"num_threads": 2})
    assert resolve_determinism(p, 150)["deterministic"] is True and p["num_threads"] == 1
