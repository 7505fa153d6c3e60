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
    from dshgs.sfm.config import SfmConfig
    from dshgs.sfm.reconstruction import resolve_determinism

    p, rec = resolve_determinism(SfmConfig(deterministic="off", num_threads=2), 20)
    assert rec == {"deterministic": False, "num_threads": 2, "seed": 0, "why": "deterministic=off"}
    p, rec = resolve_determinism(SfmConfig(num_threads=2), 151)
    assert rec["deterministic"] is False and p.num_threads == 2
    p, rec = resolve_determinism(SfmConfig(num_threads=2), 150)
    assert rec["deterministic"] is True and p.num_threads == 1


def test_image_ids_follow_the_frame_order_with_threads_too(tmp_path):
    """Feature extraction on 2 threads: the database numbers images in frame order (the
    reader is sequential), so ids never depend on which thread finished first."""
    import cv2
    import numpy as np

    from dshgs.sfm import colmap
    from dshgs.sfm.camera import camera_spec

    rng = np.random.default_rng(0)
    frames = tmp_path / "frames"
    frames.mkdir()
    names = [f"{k:05d}.png" for k in range(12)]
    for n in reversed(names):  # written in reverse: file times must not matter either
        cv2.imwrite(str(frames / n), rng.integers(0, 255, (72, 96, 3), dtype=np.uint8))
    spec = camera_spec({"width": 96, "height": 72, "K": [[80, 0, 48], [0, 80, 36], [0, 0, 1]],
                        "K_source": "guess"}, "auto", False)
    colmap.extract(tmp_path / "db.db", frames, names, spec, None, 500, num_threads=2)
    ids = colmap.image_ids_by_name(tmp_path / "db.db")
    assert [ids[n] for n in names] == list(range(1, 13))
    # the renumbered database is consistent: features and frames moved with their images
    import sqlite3

    colmap.extract(tmp_path / "db1.db", frames, names, spec, None, 500, num_threads=1)

    def per_name(db):
        con = sqlite3.connect(str(db))
        try:
            rows = dict(con.execute("SELECT i.name, k.rows FROM images i JOIN keypoints k USING (image_id)"))
            fd = list(con.execute("SELECT frame_id, data_id FROM frame_data ORDER BY frame_id"))
            return rows, fd
        finally:
            con.close()

    threaded, single = per_name(tmp_path / "db.db"), per_name(tmp_path / "db1.db")
    assert threaded == single and len(threaded[0]) == 12
    assert threaded[1] == [(k, k) for k in range(1, 13)]


def test_split_timings_moves_every_timing_out_and_keeps_the_rest():
    from dshgs.sfm.reconstruction import split_timings

    clean, timings = split_timings({"mode": "incremental", "timings_s": {"map": 1.5}, "verify": {
        "first_sfm_s": 2.0, "per_length": {3: 10, 4: 7}, "rows": [{"id": 1, "test_s": 0.1}]}, "ok": True})
    assert clean == {"mode": "incremental", "verify": {"per_length": {3: 10, 4: 7}, "rows": [{"id": 1}]}, "ok": True}
    assert timings == {"timings_s": {"map": 1.5}, "verify": {"first_sfm_s": 2.0, "rows": {"0": {"test_s": 0.1}}}}
