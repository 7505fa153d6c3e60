"""Toy SAM2- and ISNet-shaped ONNX models for tests and the benchmark (not segmenters for real use).

ISNet (make_isnet): `input` [1,3,S,S] -> `output` [1,1,S,S] (plus one side output), built like
the real export: a 2x2 max-pool and a Resize with constant target sizes back to S. output =
sigmoid(40 * red') where red' is the normalised red channel (RGB/255 - 0.5) max-pooled over
2x2 blocks: > 0.5 exactly on the 2x2 blocks (of the model input) that hold a pixel with red >= 128.

They have exactly the input/output names and shapes of the exported SAM2 encoder/decoder
(see sam2_onnx.py), so the whole ONNX path runs without weights:
  encoder: every feature map holds the average-pooled red channel of the normalised image.
  decoder: the mask is "bright pixels (feature > 0) within `radius` model-input pixels of the
           first prompt point"; mask 0's predicted IoU is 1 when a bright pixel lies within 6
           model pixels of that point, else 0; mask 1 is empty with IoU 0.5 (exercises M > 1).
On a black image with bright objects further apart than `radius`, a point on an object
returns exactly that object (at the low-res 256x256 grid).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _onnx():
    try:
        import onnx  # dev extra
        from onnx import TensorProto, helper, numpy_helper
    except ImportError as e:
        raise ImportError("the toy SAM2 ONNX models need the `onnx` package (pip install -e '.[dev]')") from e
    return onnx, TensorProto, helper, numpy_helper


def make_encoder(path: Path, S: int = 1024, input_name: str = "image") -> Path:
    onnx, TP, h, nh = _onnx()
    nodes, inits = [], []

    def c(name, arr):
        inits.append(nh.from_array(np.asarray(arr), name))
        return name

    nodes.append(h.make_node("Slice", [input_name, c("s0", np.array([0], np.int64)), c("s1", np.array([1], np.int64)),
                                       c("ax1", np.array([1], np.int64))], ["red"]))
    outs = []
    for name, ch, k in (("high_res_feats_0", 32, 4), ("high_res_feats_1", 64, 8), ("image_embed", 256, 16)):
        nodes.append(h.make_node("AveragePool", ["red"], [f"p{k}"], kernel_shape=[k, k], strides=[k, k]))
        nodes.append(h.make_node("Tile", [f"p{k}", c(f"rep{k}", np.array([1, ch, 1, 1], np.int64))], [name]))
        outs.append(h.make_tensor_value_info(name, TP.FLOAT, [1, ch, S // k, S // k]))
    g = h.make_graph(nodes, "toy_sam2_encoder", [h.make_tensor_value_info(input_name, TP.FLOAT, [1, 3, S, S])],
                     outs, inits)
    m = h.make_model(g, opset_imports=[h.make_opsetid("", 17)])
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
    return Path(path)


def make_decoder(path: Path, S: int = 1024, radius: float = 240.0, mask_res: int | None = None) -> Path:
    """mask_res: side of mask_input (default S/4; pass another value to build a mismatched file)."""
    onnx, TP, h, nh = _onnx()
    L = S // 4
    mr = mask_res or L
    nodes, inits = [], []

    def c(name, arr):
        inits.append(nh.from_array(np.asarray(arr), name))
        return name

    def n(op, ins, out, **kw):
        nodes.append(h.make_node(op, ins, [out], **kw))
        return out

    grid = (np.arange(L, dtype=np.float32) + 0.5) * (S / L)
    X = c("X", grid[None, None, None, :].repeat(L, 2))  # [1,1,L,L] model-pixel x of each cell centre
    Y = c("Y", grid[None, None, :, None].repeat(L, 3))
    i0, i1, i2 = (c(f"i{k}", np.array([k], np.int64)) for k in range(3))
    feat = n("Slice", ["high_res_feats_0", i0, i1, i1], "feat")             # [1,1,L,L]
    p0 = n("Slice", ["point_coords", i0, i1, i1], "p0")                     # [B,1,2]
    px = n("Unsqueeze", [n("Slice", [p0, i0, i1, i2], "px3"), c("ax3", np.array([3], np.int64))], "px")
    py = n("Unsqueeze", [n("Slice", [p0, i1, i2, i2], "py3"), "ax3"], "py")  # [B,1,1,1]
    dx = n("Sub", [X, px], "dx")
    dy = n("Sub", [Y, py], "dy")
    d2 = n("Add", [n("Mul", [dx, dx], "dx2"), n("Mul", [dy, dy], "dy2")], "d2")  # [B,1,L,L]
    inside = n("Cast", [n("Less", [d2, c("R2", np.array(radius ** 2, np.float32))], "in_b")], "inside", to=TP.FLOAT)
    bright = n("Cast", [n("Greater", [feat, c("zero", np.array(0, np.float32))], "br_b")], "bright", to=TP.FLOAT)
    ib = n("Mul", [inside, bright], "ib")
    logit0 = n("Sub", [n("Mul", [ib, c("twenty", np.array(20, np.float32))], "ib20"),
                       c("ten", np.array(10, np.float32))], "logit0")
    empty = n("Sub", [n("Mul", [logit0, "zero"], "z0"), "ten"], "empty")
    # keep every declared input in the graph (a real decoder reads them all)
    unused = n("Mul", [n("Add", [n("ReduceSum", ["mask_input"], "rs_m", keepdims=0),
                                 n("ReduceSum", ["has_mask_input"], "rs_h", keepdims=0)], "rs_a"), "zero"], "unused0")
    unused = n("Add", [unused, n("Mul", [n("Add", [n("ReduceSum", ["image_embed"], "rs_e", keepdims=0),
                                                   n("ReduceSum", ["high_res_feats_1"], "rs_f", keepdims=0)], "rs_b"),
                                         "zero"], "unused1")], "unused2")
    unused = n("Add", [unused, n("Mul", [n("ReduceSum", ["point_labels"], "rs_l", keepdims=0), "zero"], "u3")], "unused")
    logit0 = n("Add", [logit0, unused], "logit0u")
    n("Concat", [logit0, empty], "masks", axis=1)                            # [B,2,L,L]
    near = n("Cast", [n("Less", [d2, c("r_near", np.array(36.0, np.float32))], "near_b")], "near", to=TP.FLOAT)
    iou0 = n("ReduceMax", [n("Mul", [near, bright], "nb")], "iou0", axes=[2, 3], keepdims=0)  # [B,1]
    n("Concat", [iou0, n("Add", [n("Mul", [iou0, "zero"], "iz"), c("half", np.array(0.5, np.float32))], "iou1")],
      "iou_predictions", axis=1)
    F = TP.FLOAT
    ins = [h.make_tensor_value_info("image_embed", F, [1, 256, S // 16, S // 16]),
           h.make_tensor_value_info("high_res_feats_0", F, [1, 32, L, L]),
           h.make_tensor_value_info("high_res_feats_1", F, [1, 64, S // 8, S // 8]),
           h.make_tensor_value_info("point_coords", F, ["B", "N", 2]),
           h.make_tensor_value_info("point_labels", F, ["B", "N"]),
           h.make_tensor_value_info("mask_input", F, ["B", 1, mr, mr]),
           h.make_tensor_value_info("has_mask_input", F, [1])]
    outs = [h.make_tensor_value_info("masks", F, ["B", 2, L, L]),
            h.make_tensor_value_info("iou_predictions", F, ["B", 2])]
    g = h.make_graph(nodes, "toy_sam2_decoder", ins, outs, inits)
    m = h.make_model(g, opset_imports=[h.make_opsetid("", 17)])
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
    return Path(path)


def make_isnet(path: Path, S: int = 1024) -> Path:
    onnx, TP, h, nh = _onnx()
    inits = [nh.from_array(np.array([1, 1, S, S], np.int64), "sizes"),
             nh.from_array(np.array([0], np.int64), "c0"), nh.from_array(np.array([1], np.int64), "c1"),
             nh.from_array(np.array(40.0, np.float32), "gain")]
    nodes = [h.make_node("Slice", ["input", "c0", "c1", "c1"], ["red"]),
             h.make_node("MaxPool", ["red"], ["pooled"], kernel_shape=[2, 2], strides=[2, 2]),
             h.make_node("Resize", ["pooled", "", "", "sizes"], ["up"], mode="nearest",
                         coordinate_transformation_mode="asymmetric", nearest_mode="floor"),
             h.make_node("Mul", ["up", "gain"], ["logit"]),
             h.make_node("Sigmoid", ["logit"], ["output"]),
             h.make_node("Sigmoid", ["up"], ["1890"])]  # a side output, as the real export has
    F = TP.FLOAT
    g = h.make_graph(nodes, "toy_isnet", [h.make_tensor_value_info("input", F, [1, 3, S, S])],
                     [h.make_tensor_value_info("output", F, [1, 1, S, S]),
                      h.make_tensor_value_info("1890", F, [1, 1, S, S])], inits)
    m = h.make_model(g, opset_imports=[h.make_opsetid("", 17)])
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
    return Path(path)
