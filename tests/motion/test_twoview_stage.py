"""Stage 03 end to end on hand-made stage 01/02 artifacts: formats, verdicts, degenerate log."""
import json
import logging

import numpy as np
import pytest

from dshgs import io
from dshgs.stage import Context
from stage_module import stage_module

W, H = 160, 120
K = np.array([[150.0, 0, W / 2], [0, 150.0, H / 2], [0, 0, 1]])
MOVER = (slice(40, 80), slice(60, 110))   # rows, cols of instance 2
STILL = (slice(5, 35), slice(5, 60))      # instance 1


def _stage():
    return stage_module("03_classify")


def _world(seed, n=1500):
    rng = np.random.default_rng(seed)
    a = np.c_[rng.uniform(0, W, n), rng.uniform(0, H, n)]
    z = rng.uniform(2.0, 10.0, n)
    X = np.c_[(a - K[:2, 2]) / K[0, 0] * z[:, None], z]
    return a, X, rng


def _make(tmp_path, motion: str, frames=4, delta=1):
    src, m01, m02 = tmp_path / "source", tmp_path / "01", tmp_path / "02"
    rng = np.random.default_rng(0)
    for t in range(frames):
        io.write_image(src / "frames" / f"{t:05d}.png",
                       rng.integers(0, 255, (H, W, 3)).astype(np.uint8))
        ids = np.zeros((H, W), np.uint32)
        ids[STILL] = 1
        ids[MOVER] = 2
        io.write_exr(m01 / "masks" / f"{t:05d}.exr", {"id": ids})
    io.write_json(m01 / "instances.json", {"backend": "isnet", "instances": [
        {"id": 1, "source": "classical"}, {"id": 2, "source": "isnet"}]})
    io.write_json(src / "camera.json", {"width": W, "height": H, "fps": 10, "K": K.tolist(),
                                        "K_source": "source", "world_to_camera": None})
    for i in range(frames - delta):
        a, X, r = _world(i)
        if motion == "translate":
            t = np.array([0.25 * (i + 1) ** 0.5, 0.0, 0.05])
            Xb = X + t
        else:  # pure rotation about the vertical axis (tripod pan)
            ang = np.radians(2.0)
            R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
            Xb = X @ R.T
        b = Xb[:, :2] / Xb[:, 2:3] * K[0, 0] + K[:2, 2] + r.normal(0, 0.15, a.shape)
        col, row = np.floor(a[:, 0]).astype(int), np.floor(a[:, 1]).astype(int)
        on_mover = (row >= 40) & (row < 80) & (col >= 60) & (col < 110)
        b[on_mover] += np.array([0.0, 6.0])  # across the (horizontal) epipolar lines
        # the mover stays in its mask and hides what is behind it (as a real object does):
        # no mover match leaves the mask, no background match lands in it
        cb, rb = np.floor(b[:, 0]).astype(int), np.floor(b[:, 1]).astype(int)
        lands = (rb >= 40) & (rb < 80) & (cb >= 60) & (cb < 110)
        keep = np.where(on_mover, lands, ~lands)
        a, b = a[keep], b[keep]
        io.write_npz(m02 / "pairs" / f"{i:05d}_{i + delta:05d}.npz",
                     {"ptsA": a.astype(np.float32), "ptsB": b.astype(np.float32),
                      "certainty": np.ones(len(a), np.float32), "i": i, "j": i + delta})
    io.write_json(m02 / "pairs.json", {"backend": "hand", "delta": delta, "stride": 1,
                                       "pairs": [[i, i + delta] for i in range(frames - delta)]})
    return {"source": src, "01_sam2": m01, "02_roma": m02}


@pytest.mark.parametrize("motion", ["translate", "rotate"])
def test_stage_writes_the_mover_and_nothing_else(tmp_path, caplog, motion):
    stage = _stage()
    out = tmp_path / "out"
    out.mkdir()
    # noise frames have no colour edges to redraw the masks along: refine off
    ctx = Context(out=out, inputs=_make(tmp_path, motion),
                  params=dict(stage.PARAMS, refine="none"), show_progress=False)
    with caplog.at_level(logging.INFO):
        counts = stage.run(ctx)
    assert counts["dynamic_instances"] == 1 and counts["instances"] == 2
    expect = np.zeros((H, W), bool)
    expect[MOVER] = True
    for t in range(4):
        m = io.read_mask(out / "masks" / f"{t:05d}.png")
        assert m.shape == (H, W) and np.array_equal(m, expect), t
    scores = json.loads((out / "scores.json").read_text())
    by_id = {s["id"]: s for s in scores["instances"]}
    assert scores["focal_self_calibration"] is None  # K comes from the source here
    assert by_id[2]["verdict"] == "dynamic" and by_id[1]["verdict"] == "static"
    # which cue formed each region (01's instances.json) and which test decided it
    assert (by_id[1]["formed_by"], by_id[2]["formed_by"]) == ("classical", "isnet")
    assert by_id[2]["decided_by"].startswith("two-view") and scores["counts"] == {
        "dynamic": 1, "static": 1, "undecided": 0}
    # some mover matches land on their epipolar line by chance (lines converge to a FOE)
    assert by_id[2]["ratio"] < 0.2 and by_id[1]["ratio"] > 0.95
    assert by_id[1]["pairs_used"] == 6  # 3 pairs x 2 sides
    assert (out / "densities.png").stat().st_size > 1000
    pairs = json.loads((out / "pairs.json").read_text())["pairs"]
    if motion == "rotate":
        assert {p["model"] for p in pairs} == {"homography"}
        assert "degenerate camera motion" in caplog.text
    else:
        assert {p["model"] for p in pairs} == {"essential"}
        assert "degenerate" not in caplog.text
    for name in stage.OUTPUTS:
        assert (out / name).exists(), name


def test_stage_marks_pairs_with_too_few_matches_unusable(tmp_path, caplog):
    stage = _stage()
    inputs = _make(tmp_path, "translate")
    p = inputs["02_roma"] / "pairs" / "00000_00001.npz"
    z = io.read_npz(p)
    io.write_npz(p, {k: (v[:10] if k in ("ptsA", "ptsB", "certainty") else v) for k, v in z.items()})
    out = tmp_path / "out"
    out.mkdir()
    ctx = Context(out=out, inputs=inputs, params=dict(stage.PARAMS), show_progress=False)
    with caplog.at_level(logging.INFO):
        counts = stage.run(ctx)
    assert counts["pairs_unusable"] == 1 and counts["dynamic_instances"] == 1
    assert "unusable" in caplog.text
