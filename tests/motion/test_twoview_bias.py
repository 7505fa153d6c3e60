"""Semantic bias: a tiny ONNX model built here, and the weights-free low-texture stand-in."""
import dataclasses
import json

import numpy as np
import pytest

from dshgs.motion.twoview.bias import LowTextureBias, OnnxSemanticBias, bias_fraction
from dshgs.errors import DshgsError
from dshgs.params import configure
from dshgs.motion.twoview.config import ClassifyConfig

onnx = pytest.importorskip("onnx")


def _tiny_model(path):
    """1x1 conv: class 0 ("sky") scores blue - red, class 1 ("other") red - blue."""
    from onnx import TensorProto, helper, numpy_helper

    w = np.array([[-1, 0, 1], [1, 0, -1]], np.float32).reshape(2, 3, 1, 1)
    graph = helper.make_graph(
        [helper.make_node("Conv", ["image", "w"], ["scores"])], "tiny",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, "H", "W"])],
        [helper.make_tensor_value_info("scores", TensorProto.FLOAT, ["N", 2, "H", "W"])],
        [numpy_helper.from_array(w, "w")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    helper.set_model_props(model, {"labels": json.dumps(["sky", "other"])})
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _sky_over_red(h=16, w=32, sky_rows=6):
    img = np.zeros((h, w, 3), np.uint8)
    img[:sky_rows] = (20, 40, 220)
    img[sky_rows:] = (200, 30, 10)
    return img


def test_onnx_bias_by_name_and_by_index(tmp_path):
    path = _tiny_model(tmp_path / "tiny.onnx")
    img = _sky_over_red()
    expect = np.zeros((16, 32), bool)
    expect[:6] = True
    by_name = OnnxSemanticBias(path, ["sky"], size=(32, 16))
    assert np.array_equal(by_name(img), expect)
    by_index = OnnxSemanticBias(path, [1], size=(32, 16))
    assert np.array_equal(by_index(img), ~expect)
    with pytest.raises(DshgsError, match="road"):
        OnnxSemanticBias(path, ["road"])
    with pytest.raises(DshgsError, match="not found"):
        OnnxSemanticBias(tmp_path / "missing.onnx", ["sky"])


def test_bias_fraction_per_instance():
    ids = np.zeros((16, 32), np.uint32)
    ids[:8, :16] = 1  # 6 of its 8 rows are sky
    ids[8:, 16:] = 2
    sky = np.zeros((16, 32), bool)
    sky[:6] = True
    f = bias_fraction(sky, ids, 3)
    assert f[1] == pytest.approx(6 / 8) and f[2] == 0.0


def test_low_texture_stand_in_keeps_flat_regions_touching_top_or_bottom():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (90, 120, 3)).astype(np.uint8)  # textured everywhere
    img[:25] = 180   # flat "sky", touches the top
    img[70:] = 90    # flat "road", touches the bottom
    img[40:55, 40:80] = 128  # flat patch in the middle: not a bias region
    b = LowTextureBias(grad_thr=0.02, window=7)(img)
    assert b[:15].mean() > 0.95 and b[80:].mean() > 0.95
    assert b[45:50, 50:70].sum() == 0
    assert b[35:60].mean() < 0.05


def test_low_texture_bias_finds_flat_sky_and_says_nothing_on_a_blurred_frame():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (60, 80, 3)).astype(np.uint8)  # texture everywhere ...
    img[:20] = (90, 140, 230)                                   # ... but a flat sky band
    bias = LowTextureBias(max_cover=0.6)
    sky = bias(img)
    assert sky[:12].mean() > 0.95 and sky[30:].mean() == 0.0
    flat = np.full((60, 80, 3), 128, np.uint8)  # textureless everywhere (blur, darkness)
    assert not bias(flat).any()
    assert LowTextureBias(max_cover=1.0)(flat).all()


def test_the_bias_set_vetoes_a_low_ratio_unless_turned_off():
    from dshgs.motion.twoview import decide

    from dshgs.motion.twoview.density import InstanceDensity

    d = InstanceDensity(1, 0.001, 0.1, 0.1, 4, 200, 20, pairs_inconsistent=4, evidence_pairs=2, seen_pairs=2)
    p = configure(ClassifyConfig, **{"criterion": "ratio"})
    assert decide(d, False, p)[0] == "dynamic"
    verdict, why = decide(d, True, p)
    assert verdict == "static" and "bias set" in why
    assert decide(d, True, dataclasses.replace(p, bias_veto=False))[0] == "dynamic"
    with pytest.raises(DshgsError, match="bias_quantile"):
        configure(ClassifyConfig, **{"bias_quantile": 1.5})
