"""Stage 01 end to end on a tiny source folder: outputs, formats, bad input."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from dshgs import io
from dshgs.errors import DshgsError
from dshgs.stage import Context

sys.path.insert(0, str(Path(__file__).parent))
from test_masks_classical import pan_scene  # noqa: E402
from stage_module import stage_module


def load_stage():
    return stage_module("01_sam2")


def source(tmp, frames):
    d = tmp / "source"
    (d / "frames").mkdir(parents=True)
    for t, f in enumerate(frames):
        cv2.imwrite(str(d / "frames" / f"{t:05d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    h, w = frames[0].shape[:2]
    (d / "camera.json").write_text(json.dumps({"width": w, "height": h, "fps": 10,
                                               "K": [[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]],
                                               "K_source": "guess", "world_to_camera": None}))
    return d


def run(tmp, frames, **params):
    st = load_stage()
    p = dict(st.PARAMS)
    p.update(params)
    ctx = Context(out=tmp / "out", inputs={"source": source(tmp, frames)}, params=p, show_progress=False)
    ctx.out.mkdir()
    return st, ctx, st.run(ctx)


def test_stage_writes_the_agreed_outputs(tmp_path):
    frames, gts = pan_scene(T=5)
    st, ctx, counts = run(tmp_path, frames, classical_region_size=10)
    assert counts["backend"] == "classical" and counts["frames"] == 5
    for rel in st.OUTPUTS:
        assert (ctx.out / rel).exists(), rel
    ids = [io.read_exr(ctx.out / "masks" / f"{t:05d}.exr")["id"] for t in range(5)]
    assert ids[0].dtype == np.uint32 and ids[0].shape == (128, 192)
    inst = json.loads((ctx.out / "instances.json").read_text())
    assert inst["backend"] == "classical" and len(inst["instances"]) == counts["instances"]
    for d in inst["instances"]:
        for t, a in d["area"].items():
            assert a == int((ids[int(t)] == d["id"]).sum())
    k = np.unique(ids[0][gts[0]])
    assert len(k) == 1  # the moving box: one instance on frame 0, and the same id >= 90% of it later
    cover = [float((ids[t][gts[t]] == k[0]).mean()) for t in range(5)]
    assert min(cover) >= 0.9, cover
    sheet = cv2.imread(str(ctx.out / "contact_sheet.png"))
    assert sheet.shape[0] == 2 * 128


def test_stage_bad_input(tmp_path):
    frames, _ = pan_scene(T=3)
    with pytest.raises(DshgsError, match="only 1 frame"):
        run(tmp_path / "a", frames[:1])
    with pytest.raises(DshgsError, match="one size"):
        run(tmp_path / "b", [frames[0], cv2.resize(frames[1], (100, 60))])
    with pytest.raises(DshgsError, match="no instances found"):
        run(tmp_path / "c", [np.zeros((64, 64, 3), np.uint8)] * 3)
    with pytest.raises(DshgsError, match="onnx_encoder is not set"):
        run(tmp_path / "d", frames, backend="sam2-onnx")
    with pytest.raises(DshgsError, match="backend=.sam3.: use one of auto"):
        run(tmp_path / "e", frames, backend="sam3")


def test_stage_auto_picks_onnx_when_configured(tmp_path, caplog):
    pytest.importorskip("onnx", reason="the toy ONNX models need the `onnx` package (dev extra)")
    from dshgs.masks.tiny_onnx import make_decoder, make_encoder

    enc, dec = make_encoder(tmp_path / "e.onnx"), make_decoder(tmp_path / "d.onnx")
    img = np.zeros((256, 256, 3), np.uint8)
    img[30:50, 30:50] = 255
    img2 = np.zeros_like(img)
    img2[32:52, 33:53] = 255
    with caplog.at_level("INFO"):
        _, ctx, counts = run(tmp_path, [img, img2], onnx_encoder=str(enc), onnx_decoder=str(dec),
                             crop_n_layers=0, min_region_area=0.001)
    assert counts["backend"] == "sam2-onnx" and counts["instances"] == 1
    assert "backend sam2-onnx" in caplog.text and "without memory modules" in caplog.text
    ids = io.read_exr(ctx.out / "masks" / "00001.exr")["id"]
    assert np.array_equal(ids > 0, img2[..., 0] > 0)
