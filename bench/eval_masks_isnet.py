"""Stage 01 with the `isnet` backend on the DAVIS clips, end to end -> bench/results/masks_isnet.json.

Per clip: the first --frames frames, shrunk to max side 480 as the pipeline's ingest does and
written as PNG, through `masks.run.segment_sequence` (what stage 01 runs: classical regions,
ISNet, proposals, the EXR id maps, instances.json, the contact sheet). Reported:
- s_per_frame: wall seconds of that call per frame.
- J_salient: per frame IoU of the GT with the union of the instances whose source is "isnet"
  (the salient mask as the stage uses it: cleaned, split, carried), mean over frames.
- oracle_iou, frame_oracle_iou, id_switch_rate, regions_per_frame: eval_masks_davis.oracle_scores
  (the instances > 50 % inside the GT over the clip, united: how whole the objects are).
--probe-sizes S ...: first, ISNet's own mask (probability > 0.5, nothing else) against the GT on
every 8th frame of each clip at each input side S (how isnet_size was chosen).
Needs the installed model (make setup) and $DSHGS_DATA/davis.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from dshgs import io
from dshgs.artifacts import read_id_maps
from dshgs.masks import isnet_fetch, load_frames
from dshgs.masks.config import MasksConfig
from dshgs.masks.isnet import IsnetModel
from dshgs.masks.run import segment_sequence

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from eval_masks_davis import oracle_scores  # noqa: E402  (bench/ is not a package)


def davis_clip(clip: Path, n: int | None, step: int = 1, max_side: int = 480):
    """Frames (uint8 RGB at max side 480) and GT masks (bool) of the first n frames, every step-th."""
    frames = load_frames(sorted((clip / "frames").glob("*.jpg"))[:n:step], max_side)
    h, w = frames[0].shape[:2]
    gt = np.stack([cv2.resize(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), (w, h), interpolation=cv2.INTER_NEAREST)
                   > 127 for p in sorted((clip / "masks").glob("*.png"))[:n:step]])
    return frames, gt


def probe_sizes(davis: Path, clips: list[str], sizes: list[int], model: Path) -> dict:
    """{side: {clip: mean J of ISNet's thresholded mask on every 8th frame}, "mean": ...}."""
    out = {}
    for S in sizes:
        m = IsnetModel(model, S)
        per = {}
        for c in clips:
            frames, gt = davis_clip(davis / c, None, step=8)
            per[c] = float(np.mean([((p := m.probability(f) > 0.5) & g).sum() / max((p | g).sum(), 1)
                                    for f, g in zip(frames, gt)]))
        out[str(S)] = {"clips": per, "mean": float(np.mean(list(per.values())))}
        print("size", S, json.dumps({k: round(v, 3) for k, v in per.items()}), "mean", round(out[str(S)]["mean"], 3),
              flush=True)
    return out


def score_clip(clip: Path, n: int, cfg: MasksConfig, max_side: int = 480) -> dict:
    frames, gt = davis_clip(clip, n or None, max_side=max_side)
    h, w = frames[0].shape[:2]
    with tempfile.TemporaryDirectory() as d:
        src, out = Path(d) / "frames", Path(d) / "out"
        src.mkdir()
        out.mkdir()
        paths = [src / f"{t:05d}.png" for t in range(len(frames))]
        for p, f in zip(paths, frames):
            io.write_image(p, f)
        t0 = time.perf_counter()
        counts = segment_sequence(paths, cfg, out)
        dt = (time.perf_counter() - t0) / len(frames)
        ids = np.stack(read_id_maps(out))
        inst = io.read_json(out / "instances.json")["instances"]
    salient_ids = [d["id"] for d in inst if d["source"] == "isnet"]
    salient = np.isin(ids, salient_ids)
    J = [float((s & g).sum() / max((s | g).sum(), 1)) for s, g in zip(salient, gt)]
    s = oracle_scores(ids, gt)
    s.update(frames=len(frames), size=[w, h], s_per_frame=dt, J_salient=float(np.mean(J)),
             salient_objects=len(salient_ids), instances=counts["instances"], backend=counts["backend"])
    return s


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("DSHGS_DATA", str(ROOT.parent / "shared" / "data")))
    ap.add_argument("--clips", nargs="*", default=None)
    ap.add_argument("--frames", type=int, default=0, help="the first N frames of each clip (0: all)")
    ap.add_argument("--size", type=int, default=MasksConfig.isnet_size)
    ap.add_argument("--every", type=int, default=MasksConfig.isnet_every)
    ap.add_argument("--probe-sizes", type=int, nargs="*", default=[])
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "masks_isnet.json"))
    a = ap.parse_args(argv)
    davis = Path(a.data) / "davis"
    if not davis.is_dir():
        raise SystemExit(f"no DAVIS data at {davis}; set DSHGS_DATA")
    path, problem = isnet_fetch.check_installed()
    if problem:
        raise SystemExit(problem)
    cfg = MasksConfig(backend="isnet", isnet_size=a.size, isnet_every=a.every)
    clips = a.clips or sorted(p.name for p in davis.iterdir() if p.is_dir())
    probe = probe_sizes(davis, clips, a.probe_sizes, path) if a.probe_sizes else None
    res = {}
    for c in clips:
        res[c] = score_clip(davis / c, a.frames, cfg)
        print(c, json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in res[c].items()}), flush=True)
    keys = ["s_per_frame", "J_salient", "oracle_iou", "frame_oracle_iou", "id_switch_rate", "regions_per_frame"]
    mean = {k: float(np.mean([res[c][k] for c in res])) for k in keys}
    print("mean", json.dumps({k: round(v, 3) for k, v in mean.items()}))
    out = {"backend": "isnet", "model": {"file": path.name, "sha256": isnet_fetch.MODELS["small"]["sha256"]},
           "config": {k: v for k, v in dataclasses.asdict(cfg).items() if k.startswith(("isnet_", "min_region"))},
           "frames_per_clip": a.frames, "max_side": 480, "clips": res, "mean": mean,
           "size_probe": probe,
           "machine": f"shared 2-core CPU (other jobs running: noisy), OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}"}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
