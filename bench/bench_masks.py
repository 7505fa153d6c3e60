"""Seconds per frame of the mask backends that run on this machine -> bench/results/masks_speed.json.

classical: 10 DAVIS blackswan frames at max_side 480 (or a synthetic pan when the data is absent).
sam2-onnx: the TOY SAM2-shaped ONNX models (dshgs.masks.tiny_onnx), so it measures our AMG and
propagation code plus onnxruntime overhead, NOT a real SAM2 encoder (which costs far more).
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dshgs.masks import get_backend, load_frames

ROOT = Path(__file__).resolve().parents[1]


def main():
    data = Path(os.environ.get("DSHGS_DATA", ROOT.parent / "shared" / "data")) / "davis" / "blackswan" / "frames"
    if data.is_dir():
        frames, what = load_frames(sorted(data.glob("*.jpg"))[:10], 480), "davis/blackswan[:10] 480x270"
    else:
        sys.path.insert(0, str(ROOT / "tests"))
        from test_masks_classical import pan_scene
        frames, what = pan_scene(T=10)[0], "synthetic pan 192x128"
    res = {}
    t0 = time.perf_counter()
    get_backend("classical").run(frames)
    res["classical"] = {"s_per_frame": (time.perf_counter() - t0) / len(frames), "frames": what}
    try:
        from dshgs.masks.tiny_onnx import make_decoder, make_encoder
        with tempfile.TemporaryDirectory() as d:
            enc, dec = make_encoder(Path(d) / "e.onnx"), make_decoder(Path(d) / "d.onnx")
            be = get_backend("sam2-onnx", encoder=enc, decoder=dec, points_per_side=16, crop_n_layers=1,
                             reseed_every=5)
            fr = frames[:6]
            t0 = time.perf_counter()
            be.run(fr)
            res["sam2-onnx (toy model)"] = {"s_per_frame": (time.perf_counter() - t0) / len(fr), "frames": what + " (first 6)",
                                            "note": "toy SAM2-shaped ONNX graphs; points_per_side 16, 1 crop layer, reseed every 5"}
    except ImportError as e:
        res["sam2-onnx (toy model)"] = {"skipped": str(e)}
    res["machine"] = "shared 2-core CPU (other jobs running: noisy)"
    out = ROOT / "bench" / "results" / "masks_speed.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
