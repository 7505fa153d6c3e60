"""Score the `classical` mask backend on the DAVIS clips in $DSHGS_DATA/davis.

Per clip (frames shrunk so the longer side is --max-side, GT resized nearest):
- oracle_iou: choose every tracked instance whose pixels, summed over the clip, are > 50% inside
  the GT object; per frame IoU of the union of the chosen instances with GT; mean over frames.
- frame_oracle_iou: the same choice made per frame (an upper bound: what segmentation alone allows).
- id_switch_rate: the GT object's main id (instance with the largest overlap) changes between
  consecutive frames, as a fraction of frame pairs; n_main_ids: distinct main ids over the clip.
- regions_per_frame, s_per_frame.
Writes bench/results/masks_davis.json.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np

from dshgs.masks import get_backend, load_frames

ROOT = Path(__file__).resolve().parents[1]


def oracle_scores(ids: np.ndarray, gt: np.ndarray) -> dict:
    """ids uint32 [T,H,W], gt bool [T,H,W]."""
    T = ids.shape[0]
    n = int(ids.max()) + 1
    inter = np.bincount(ids[gt], minlength=n).astype(np.float64)
    area = np.bincount(ids.ravel(), minlength=n).astype(np.float64)
    chosen = (inter > 0.5 * np.maximum(area, 1))
    chosen[0] = False
    ious, fious, main = [], [], []
    for t in range(T):
        u = chosen[ids[t]]
        g = gt[t]
        union = (u | g).sum()
        ious.append((u & g).sum() / union if union else 1.0)
        fi = np.bincount(ids[t][g], minlength=n).astype(np.float64)
        fa = np.bincount(ids[t].ravel(), minlength=n).astype(np.float64)
        fc = fi > 0.5 * np.maximum(fa, 1)
        fc[0] = False
        fu = fc[ids[t]]
        un = (fu | g).sum()
        fious.append((fu & g).sum() / un if un else 1.0)
        main.append(int(np.argmax(fi[1:]) + 1) if fi[1:].max() > 0 else 0)
    switches = sum(main[t] != main[t - 1] for t in range(1, T))
    return {"oracle_iou": float(np.mean(ious)), "frame_oracle_iou": float(np.mean(fious)),
            "id_switch_rate": switches / max(T - 1, 1), "n_main_ids": len(set(main) - {0}),
            "chosen_instances": int(chosen.sum()),
            "regions_per_frame": float(np.mean([len(np.unique(ids[t])) for t in range(T)]))}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("DSHGS_DATA", str(ROOT.parent / "shared" / "data")))
    ap.add_argument("--max-side", type=int, default=480)
    ap.add_argument("--clips", nargs="*", default=None)
    ap.add_argument("--set", nargs="*", default=[], help="classical config overrides k=v")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "masks_davis.json"))
    a = ap.parse_args(argv)
    davis = Path(a.data) / "davis"
    if not davis.is_dir():
        raise SystemExit(f"no DAVIS data at {davis}; set DSHGS_DATA")
    conf = {}
    for kv in a.set:
        k, v = kv.split("=")
        conf[k] = float(v) if "." in v else int(v)
    clips = a.clips or sorted(p.name for p in davis.iterdir() if p.is_dir())
    res = {}
    for c in clips:
        fr = load_frames(sorted((davis / c / "frames").glob("*.jpg")), a.max_side)
        h, w = fr[0].shape[:2]
        gt = np.stack([cv2.resize(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), (w, h),
                                  interpolation=cv2.INTER_NEAREST) > 127
                       for p in sorted((davis / c / "masks").glob("*.png"))])
        be = get_backend("classical", **conf)
        t0 = time.perf_counter()
        r = be.run(fr)
        dt = (time.perf_counter() - t0) / len(fr)
        s = oracle_scores(r.ids, gt)
        s.update(frames=len(fr), size=[w, h], s_per_frame=dt)
        res[c] = s
        print(c, json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in s.items()}), flush=True)
    keys = ["oracle_iou", "frame_oracle_iou", "id_switch_rate", "regions_per_frame", "s_per_frame"]
    mean = {k: float(np.mean([res[c][k] for c in res])) for k in keys}
    print("mean", json.dumps({k: round(v, 3) for k, v in mean.items()}))
    out = {"backend": "classical", "max_side": a.max_side, "config": be.cfg.__dict__, "clips": res, "mean": mean,
           "note": "oracle: instances > 50% inside GT over the whole clip; timings on a shared 2-core CPU"}
    if not a.clips:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
