"""Instance masks through a video (stage 01). One backend per module, picked by `get_backend`.

Backends: "classical" (no weights), "isnet" (ISNet's salient objects over the classical
instances; isnet_fetch.py installs its model), "sam2-onnx" (onnxruntime + exported SAM2
parts), "sam2" (the official package). Each has `run(frames, progress=..., log=...) -> MaskResult`.
"""
from __future__ import annotations

from ..errors import DshgsError
from .common import MaskResult, check_frames, load_frames, contact_sheet

BACKENDS = ("classical", "isnet", "sam2-onnx", "sam2")


def get_backend(name: str, **conf):
    """Instantiate backend `name` with its config keywords."""
    if name == "classical":
        from .classical import ClassicalBackend
        return ClassicalBackend(**conf)
    if name == "isnet":
        from .isnet import IsnetBackend
        return IsnetBackend(**conf)
    if name == "sam2-onnx":
        from .sam2_onnx import Sam2OnnxBackend
        return Sam2OnnxBackend(**conf)
    if name == "sam2":
        from .sam2_official import Sam2Backend
        return Sam2Backend(**conf)
    raise DshgsError(f"01_sam2.backend: unknown backend {name!r}; use one of auto, {', '.join(BACKENDS)}")


__all__ = ["get_backend", "MaskResult", "check_frames", "load_frames", "contact_sheet", "BACKENDS"]
