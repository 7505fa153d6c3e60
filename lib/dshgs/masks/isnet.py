"""`isnet` mask backend: salient objects from ISNet (DIS, ECCV 2022) over the classical instances.

Model (installed by isnet_fetch.py; MIT): in `input` float32 [1,3,1024,1024], the frame
resized to the square, RGB/255 - 0.5; out `output` float32 [1,1,1024,1024], foreground
probability (the other outputs are side outputs, dropped).

Input size: the exported graph is fixed at 1024 because its Resize nodes hold constant
target sizes. Every one of them scales by a whole factor, so at load the sizes become those
factors (`scales`) and the input side free: the model runs at `size` (a multiple of 64, so the
six 2x poolings divide evenly). On DAVIS frames at 480 px, 768 scores a higher J than both 640
and 1024 at about half of 1024's time (bench/results/masks.md). Without the `onnx` package the graph runs at its own 1024.

Frames: the classical backend segments and tracks every frame; ISNet runs on every `every`-th
frame; proposals.py turns its mask into tracked objects split on the classical edges and
keeps the classical instances outside it. Saliency proposes objects; it never decides that
anything moves (stage 03 does).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import DshgsError
from .classical import ClassicalBackend
from .common import MaskResult, check_frames
from .proposals import combine, track_objects

INPUT, OUTPUT = "input", "output"
STEP = 64  # input sides must be multiples of this (six 2x poolings)


def free_input_size(model) -> bool:
    """Rewrite an onnx ModelProto in place: constant Resize sizes -> their scale factors, input
    and output spatial dims free, only OUTPUT kept. False when a Resize input's shape is unknown."""
    import onnx
    from onnx import numpy_helper

    if not model.graph.value_info:
        model.CopyFrom(onnx.shape_inference.infer_shapes(model))
    g = model.graph
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
              for v in (*g.value_info, *g.input, *g.output)}
    consts = {i.name: i for i in g.initializer}
    for k, node in enumerate(g.node):
        if node.op_type != "Resize" or len(node.input) != 4 or node.input[3] not in consts:
            continue
        src = shapes.get(node.input[0])
        if not src or 0 in src:
            return False
        scales = numpy_helper.to_array(consts[node.input[3]]).astype(np.float64) / np.array(src, np.float64)
        name = f"dshgs_resize_scales_{k}"
        g.initializer.append(numpy_helper.from_array(scales.astype(np.float32), name))
        node.input[2] = name
        del node.input[3]
    del g.value_info[:]
    keep = [o for o in g.output if o.name == OUTPUT]
    del g.output[:]
    g.output.extend(keep)
    for v in (*g.input, *g.output):
        for axis, label in ((2, "height"), (3, "width")):
            v.type.tensor_type.shape.dim[axis].dim_param = label
    return True


class IsnetModel:
    """ISNet on onnxruntime: `probability(img)` -> float32 [h,w] foreground probability."""

    def __init__(self, path: Path, size: int = 768, threads: int = 2):
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise DshgsError(f"01_sam2.isnet_model: {path} does not exist; install it with make setup "
                             "(python -m dshgs.masks.isnet_fetch) or set backend=classical")
        if size % STEP:
            raise DshgsError(f"01_sam2.isnet_size={size} is not a multiple of {STEP}; use e.g. 640")
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.log_severity_level = 3
        self.notes: list[str] = []
        graph = self._graph(path, size)
        try:
            self.sess = ort.InferenceSession(graph, so, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            raise DshgsError(f"01_sam2.isnet_model: cannot load {path} as ONNX ({str(e).splitlines()[0][:120]}); "
                             "reinstall it with python -m dshgs.masks.isnet_fetch --force") from None
        ins, outs = {i.name: i.shape for i in self.sess.get_inputs()}, {o.name for o in self.sess.get_outputs()}
        shape = ins.get(INPUT)
        if shape is None or OUTPUT not in outs or len(shape) != 4 or shape[:2] != [1, 3]:
            raise DshgsError(f"01_sam2.isnet_model: {path} has inputs {sorted(ins)} / outputs {sorted(outs)}; "
                             f"expected {INPUT!r} [1,3,S,S] and {OUTPUT!r} (an ISNet export)")
        self.size = size if not isinstance(shape[2], int) else shape[2]
        if self.size != size:
            self.notes.append(f"isnet: the graph is fixed at {self.size} px; ran there, not at isnet_size={size}")

    def _graph(self, path: Path, size: int):
        """The file's bytes, rewritten to take `size` px when that differs from the graph's own."""
        try:
            import onnx
        except ImportError:
            self.notes.append("isnet: the onnx package is missing (pip install -e '.[dev]'), so the graph "
                              "keeps its fixed input size")
            return str(path)
        try:
            model = onnx.load(str(path))
        except Exception as e:  # protobuf's DecodeError and friends
            raise DshgsError(f"01_sam2.isnet_model: cannot load {path} as ONNX ({type(e).__name__}); "
                             "reinstall it with python -m dshgs.masks.isnet_fetch --force") from None
        dims = [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim] if model.graph.input else []
        if dims[2:] == [size, size] or not free_input_size(model):
            return str(path)
        return model.SerializeToString()

    def probability(self, img: np.ndarray) -> np.ndarray:
        h, w = img.shape[:2]
        S = self.size
        x = cv2.resize(img, (S, S), interpolation=cv2.INTER_AREA if max(h, w) > S else cv2.INTER_LINEAR)
        x = (x.astype(np.float32) / 255.0 - 0.5).transpose(2, 0, 1)[None]
        p = self.sess.run([OUTPUT], {INPUT: np.ascontiguousarray(x)})[0][0, 0]
        return cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR)


class IsnetBackend:
    """Classical instances with ISNet's salient objects over them. `run(frames)` -> MaskResult."""

    name = "isnet"

    def __init__(self, model: Path, size: int = 768, every: int = 2, threshold: float = 0.5,
                 min_region_area: float = 0.004, **classical):
        if every < 1:
            raise DshgsError(f"01_sam2.isnet_every={every}: use 1 (every frame) or more")
        self.every, self.threshold, self.min_region_area = int(every), float(threshold), float(min_region_area)
        self.classical = ClassicalBackend(min_region_area=min_region_area, **classical)
        self.model = IsnetModel(model, size)

    def run(self, frames: list[np.ndarray], progress=lambda it, **kw: it, log=None) -> MaskResult:
        check_frames(frames)
        regions = self.classical.run(frames, progress=progress).ids
        h, w = frames[0].shape[:2]
        min_px = self.min_region_area * h * w
        objects = track_objects(frames, regions, lambda t: self.model.probability(frames[t]) > self.threshold,
                                self.every, min_px, progress)
        ids, sources = combine(objects, regions, min_px, object_source=self.name)
        res = MaskResult.from_ids(ids, backend=self.name, sources=sources,
                                  config={"size": self.model.size, "every": self.every, "threshold": self.threshold})
        n_obj = sum(s == self.name for s in sources.values())
        res.notes += self.model.notes
        res.notes.append(f"isnet: ISNet at {self.model.size}x{self.model.size} on 1 frame in {self.every}; "
                         f"{n_obj} salient object(s), {len(sources) - n_obj} classical instance(s) outside them")
        return res
