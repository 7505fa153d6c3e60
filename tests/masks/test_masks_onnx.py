"""The sam2-onnx path (AMG, propagation, model checks) on toy SAM2-shaped ONNX graphs."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("onnx", reason="the toy ONNX models are built with the `onnx` package (dev extra)")

from dshgs.errors import DshgsError
from dshgs.masks import get_backend
from dshgs.masks.amg import AmgConfig, box_iou, generate, nms, point_grid, stability_score
from dshgs.masks.sam2_onnx import OnnxPredictor
from dshgs.masks.tiny_onnx import make_decoder, make_encoder


def square(shape, x0, y0, w, h):
    m = np.zeros(shape, bool)
    m[y0:y0 + h, x0:x0 + w] = True
    return m


def disc(shape, cx, cy, r):
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    return (xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2 < r * r


def scene(objs, shape=(256, 256)):
    img = np.zeros(shape + (3,), np.uint8)
    for m in objs:
        img[m] = 255
    return img


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    d = tmp_path_factory.mktemp("toy_sam2")
    return make_encoder(d / "enc.onnx"), make_decoder(d / "dec.onnx")


SH = (256, 256)
OBJS = [square(SH, 20, 20, 20, 20), disc(SH, 200, 60, 10), square(SH, 100, 190, 20, 18)]


def test_amg_returns_exactly_the_objects(models):
    pred = OnnxPredictor(*models)
    cfg = AmgConfig(points_per_side=16, points_per_batch=50, crop_n_layers=0, min_region_area=0.001)
    out = generate(pred, scene(OBJS), cfg)
    assert len(out) == 3
    # sorted by area, largest first: square 400 px, rect 360 px, disc ~316 px
    for o, gt in zip(out, [OBJS[0], OBJS[2], OBJS[1]]):
        assert np.array_equal(o["mask"], gt)
        assert o["score"] == 1.0


def test_amg_with_crop_layer_finds_the_same_objects(models):
    pred = OnnxPredictor(*models)
    cfg = AmgConfig(points_per_side=10, points_per_batch=128, crop_n_layers=1, min_region_area=0.001)
    out = generate(pred, scene(OBJS), cfg)
    assert len(out) == 3
    for o in out:
        ious = [(o["mask"] & g).sum() / (o["mask"] | g).sum() for g in OBJS]
        assert max(ious) > 0.85, ious
    assert sorted(int(np.argmax([(o["mask"] & g).sum() for g in OBJS])) for o in out) == [0, 1, 2]


def test_thresholds_filter(models):
    pred = OnnxPredictor(*models)
    # predicted IoU of every real mask is exactly 1.0: a threshold of 1.0 keeps nothing
    assert generate(pred, scene(OBJS), AmgConfig(points_per_side=8, crop_n_layers=0, pred_iou_thresh=1.0)) == []
    # a small-region limit above every object's area removes them all
    assert generate(pred, scene(OBJS), AmgConfig(points_per_side=8, crop_n_layers=0, min_region_area=0.01)) == []


def test_propagation_keeps_ids_and_reseeding_adds_new_objects(models):
    T = 6
    frames, gts = [], []
    for t in range(T):
        objs = [square(SH, 20 + 3 * t, 20, 20, 20), disc(SH, 200, 60 + 2 * t, 10),
                square(SH, 100 - 2 * t, 190, 20, 18)]
        if t >= 4:
            objs.append(square(SH, 200, 180, 24, 24))  # enters at frame 4
        frames.append(scene(objs))
        gts.append(objs)
    be = get_backend("sam2-onnx", encoder=models[0], decoder=models[1], reseed_every=2, merge_iou=0.5,
                     points_per_side=16, crop_n_layers=0, min_region_area=0.001)
    res = be.run(frames)
    first = [int(np.unique(res.ids[0][g])[0]) for g in gts[0]]
    assert len(set(first)) == 3 and 0 not in first
    for t in range(T):
        for k, g in enumerate(gts[t][:3]):
            assert np.all(res.ids[t][g] == first[k]), (t, k)
        assert np.count_nonzero(res.ids[t]) == sum(int(g.sum()) for g in gts[t])
    new = np.unique(res.ids[4][gts[4][3]])
    assert len(new) == 1 and int(new[0]) not in first
    assert np.all(res.ids[5][gts[5][3]] == new[0])
    inst = {d["id"]: d for d in res.instances}
    assert inst[int(new[0])]["first"] == 4 and inst[first[0]]["first"] == 0 and inst[first[0]]["last"] == 5
    assert any("without memory modules" in n for n in res.notes)


def test_missing_and_mismatched_models_give_clear_errors(models, tmp_path):
    enc, dec = models
    with pytest.raises(DshgsError, match="does not exist"):
        OnnxPredictor(tmp_path / "nope.onnx", dec)
    (tmp_path / "junk.onnx").write_bytes(b"not an onnx file")
    with pytest.raises(DshgsError, match="cannot load"):
        OnnxPredictor(tmp_path / "junk.onnx", dec)
    with pytest.raises(DshgsError, match="no tensor 'image'"):
        OnnxPredictor(make_encoder(tmp_path / "e2.onnx", input_name="pixels"), dec)
    with pytest.raises(DshgsError, match="mask_input"):
        OnnxPredictor(enc, make_decoder(tmp_path / "d2.onnx", mask_res=128))
    with pytest.raises(DshgsError, match="image_embed"):
        OnnxPredictor(make_encoder(tmp_path / "e3.onnx", S=512), dec)  # 512-input encoder, 1024 decoder


def test_numpy_helpers_against_hand_values():
    assert np.allclose(point_grid(2), [[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]])
    a = np.array([[0, 0, 9, 9], [5, 0, 14, 9], [100, 100, 109, 109]], float)
    iou = box_iou(a, a)
    assert np.isclose(iou[0, 1], 50 / 150) and iou[0, 2] == 0 and np.allclose(np.diag(iou), 1)
    assert list(nms(a, np.array([0.9, 0.95, 0.1]), 0.4)) == [1, 0, 2]
    assert list(nms(a, np.array([0.9, 0.95, 0.1]), 0.3)) == [1, 2]  # IoU 1/3
    logit = np.array([[[-2.0, -0.5, 0.5, 2.0]]])  # > 1: 1 px; > -1: 3 px
    assert np.isclose(stability_score(logit, 0.0, 1.0)[0], 1 / 3)
