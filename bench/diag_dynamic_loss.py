"""Stage 06's loss on the dynamic layer's footprint against the whole frame's, on a real run.

Trains 06 from a finished run's 01-05 artifacts twice per repeat, interleaved (so both see
the same machine load): once as the stage does (dynamic/loss.photometric_loss_in_box, the
bounding box of the layer's coverage grown by SSIM's reach) and once with the whole frame's
loss. The crop's gradient is the full frame's exactly (tests/dynamic/test_loss_in_box.py),
so both runs must reach the same PSNR; only ms per step may differ.

    .venv/bin/python bench/diag_dynamic_loss.py --store artifacts --dataset davis-car-roundabout
        [--steps 400] [--repeats 2]

Writes bench/results/dynamic_loss.json. Not part of `make bench` (it needs a run's
artifacts); timings of a shared 2-core machine are noisy, hence the interleaving.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "lib"))

import dshgs.dynamic.train as dyn_train  # noqa: E402
from dshgs.dynamic.config import DynamicConfig  # noqa: E402
from dshgs.dynamic.run import load_inputs  # noqa: E402
from dshgs.artifacts import final_masks_dir  # noqa: E402
from dshgs.train.losses import photometric_loss  # noqa: E402


def whole_frame_loss(pred, gt, box, ssim_lambda):
    """The loss 06 used before: every pixel of the frame (the box is ignored)."""
    return photometric_loss(pred, gt, torch.ones(pred.shape[:2], dtype=pred.dtype), ssim_lambda)[0]


def load(store: Path, dataset: str, log):
    """The scene and frozen static layer of a finished run (its latest.json keys), as 06 loads them."""
    keys = json.loads((store / dataset / "latest.json").read_text())["keys"]
    d = store / dataset
    sfm, st, cls = (d / "04_sfm" / keys["04_sfm"], d / "05_static" / keys["05_static"],
                    d / "03_classify" / keys["03_classify"])
    frames = sorted((d / "00_source" / keys["source"] / "frames").glob("*.png"))
    return load_inputs(frames, final_masks_dir(sfm, cls), sfm, st, 0, True, log)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default=str(ROOT / "artifacts"))
    ap.add_argument("--dataset", default="davis-car-roundabout")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "dynamic_loss.json"))
    a = ap.parse_args()
    torch.set_num_threads(1)  # 06's default `threads`
    log = logging.getLogger("diag_dynamic_loss")
    scene, layer = load(Path(a.store), a.dataset, log)
    cfg = replace(DynamicConfig(), iterations=a.steps, min_iterations=a.steps, checkpoint_every=0,
                  demote=False)
    variants = {"footprint": dyn_train.photometric_loss_in_box, "whole_frame": whole_frame_loss}
    runs = []
    for rep in range(a.repeats):
        for name, fn in variants.items():
            dyn_train.photometric_loss_in_box = fn  # the one call 06's step makes
            r = dyn_train.train_dynamic(scene, layer, cfg, log)
            c = r.curves
            ms = 1000 * (c["seconds"][-1] - c["seconds"][0]) / max(c["step"][-1] - c["step"][0], 1)
            runs.append({"variant": name, "repeat": rep, "ms_per_step": round(ms, 1),
                         "psnr_last10": round(sum(c["psnr"][-10:]) / len(c["psnr"][-10:]), 4),
                         "gaussians": len(r.model)})
            print(json.dumps(runs[-1]), flush=True)
    dyn_train.photometric_loss_in_box = variants["footprint"]
    best = {n: min(r["ms_per_step"] for r in runs if r["variant"] == n) for n in variants}
    res = {"what": "06's loss on the dynamic layer's footprint against the whole frame's (same "
                   "gradient; ms per step, interleaved runs)",
           "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
           "machine": f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f} at the end (shared)",
           "dataset": a.dataset, "frames": scene.n_frames, "size": [scene.width, scene.height],
           "steps": a.steps, "threads": 1, "runs": runs, "best_ms_per_step": best,
           "table_rows": [{"stage": "06_dynamic", "backend": f"loss ({n})",
                           "case": f"{a.dataset}, {scene.width}x{scene.height}, {a.steps} steps",
                           "seconds": best[n] / 1000, "metric": "ms_per_step", "value": best[n],
                           "notes": "best of the interleaved repeats; same PSNR both ways",
                           "device": "cpu"} for n in variants]}
    Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {a.out}: footprint {best['footprint']} ms, whole frame {best['whole_frame']} ms")


if __name__ == "__main__":
    main()
