"""The official-sam2 backend: runs only where the `sam2` package is installed."""
from __future__ import annotations

import importlib.util

import pytest

from dshgs.errors import DshgsError
from dshgs.masks.select import backend_conf, pick_backend

HAS_SAM2 = importlib.util.find_spec("sam2") is not None


def test_auto_falls_back_to_classical_and_says_why():
    name, why = pick_backend({"backend": "auto", "sam2_checkpoint": "", "onnx_encoder": "", "onnx_decoder": ""})
    assert name == "classical" and "sam2_checkpoint is not set" in why
    name, _ = pick_backend({"backend": "auto", "sam2_checkpoint": "", "onnx_encoder": "e", "onnx_decoder": "d"})
    assert name == "sam2-onnx"
    with pytest.raises(DshgsError, match="sam2_checkpoint is not set"):
        backend_conf("sam2", {"sam2_checkpoint": "", "sam2_config": ""})


@pytest.mark.skipif(not HAS_SAM2, reason="the optional `sam2` package is not installed (pip install -e '.[sam2]')")
def test_sam2_backend_random_model_two_frames(tmp_path):
    import numpy as np
    import torch
    from sam2.build_sam import build_sam2

    from dshgs.masks import get_backend

    torch.manual_seed(0)
    cfg = "configs/sam2.1/sam2.1_hiera_t.yaml"
    model = build_sam2(cfg, None, device="cpu")  # randomly initialised
    ckpt = tmp_path / "random.pt"
    torch.save({"model": model.state_dict()}, ckpt)
    be = get_backend("sam2", checkpoint=ckpt, config=cfg, points_per_side=4, crop_n_layers=0,
                     pred_iou_thresh=0.0, stability_score_thresh=0.0)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)] * 2
    res = be.run(frames)
    assert res.ids.shape == (2, 64, 64) and res.ids.dtype == np.uint32 and res.backend == "sam2"
