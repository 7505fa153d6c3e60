"""LPIPS through onnxruntime, from an ONNX file the user supplies (no weights ship with dshgs).

The model is expected to be an export of `lpips.LPIPS(...).forward(in0, in1)`: two inputs
[N,3,H,W] float32 RGB in [-1,1], one output whose mean is the distance. A model with fixed
spatial input dims gets the images resized (area) to them. Without a model, LPIPS is null.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import DshgsError


class LpipsOnnx:
    """`LpipsOnnx(path)(a, b) -> float` for [H,W,3] RGB images in [0,1]."""

    def __init__(self, path: Path):
        path = Path(path)
        if not path.is_file():
            raise DshgsError(f"LPIPS model {path}: no such file; pass an LPIPS ONNX export or leave LPIPS off")
        import onnxruntime as ort  # only when LPIPS is asked for

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 2
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as err:  # onnxruntime raises its own types for corrupt models
            raise DshgsError(f"LPIPS model {path}: onnxruntime cannot load it ({err}); re-export the model") from err
        inputs = self.session.get_inputs()
        if len(inputs) != 2:
            raise DshgsError(f"LPIPS model {path}: expected 2 inputs (in0, in1), found {len(inputs)}")
        self.names = [i.name for i in inputs]
        shape = inputs[0].shape
        self.fixed_hw = (shape[2], shape[3]) if all(isinstance(d, int) for d in shape[2:4]) else None
        self.path = path

    def _tensor(self, img: np.ndarray) -> np.ndarray:
        x = np.asarray(img, dtype=np.float32)
        if x.ndim != 3 or x.shape[2] != 3:
            raise DshgsError(f"LPIPS: expected an [H,W,3] image, got shape {x.shape}")
        if self.fixed_hw is not None and x.shape[:2] != self.fixed_hw:
            x = cv2.resize(x, (self.fixed_hw[1], self.fixed_hw[0]), interpolation=cv2.INTER_AREA)
        return (x * 2.0 - 1.0).transpose(2, 0, 1)[None].copy()

    def __call__(self, a: np.ndarray, b: np.ndarray) -> float:
        out = self.session.run(None, {self.names[0]: self._tensor(a), self.names[1]: self._tensor(b)})
        return float(np.mean(out[0]))
