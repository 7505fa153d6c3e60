"""Dev DAVIS, the final dynamic masks (04's, after the multi-view verification) of the
pipeline's own run up to 04_sfm, per stage-01 backend: mean J against the hand-made masks
per clip, with 03's two-view masks beside them and the seconds of 01 and of 01-04.

    .venv/bin/python bench/eval_final_masks_davis.py                     # backend auto, 8 clips
    .venv/bin/python bench/eval_final_masks_davis.py --backends classical isnet --clips dog,camel

Writes bench/results/final_masks_davis.json (after every clip).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BENCH_TIMEOUT_S = 7200
CLIPS = ("blackswan", "bmx-trees", "breakdance", "camel", "car-roundabout", "car-shadow", "dog", "horsejump-high")


def data_root() -> Path:
    return Path(os.environ.get("DSHGS_DATA", ROOT.parent / "shared" / "data")) / "davis"


def artifact(store: Path, name: str, stage: str, keys: dict | None = None) -> Path:
    """The artifact of `stage` that the run used (`keys`: stage -> key from its summary table);
    else the newest finished one (a store kept between runs of changed code holds several)."""
    if keys and stage in keys and (store / name / stage / keys[stage] / "manifest.json").is_file():
        return store / name / stage / keys[stage]
    done = [p for p in (store / name / stage).iterdir() if (p / "manifest.json").is_file()]
    return max(done, key=lambda p: (p / "manifest.json").stat().st_mtime)


def mean_j(mask_dir: Path, gt_dir: Path) -> tuple[float, list[float]]:
    js = []
    for g in sorted(gt_dir.glob("*.png")):
        gt = cv2.imread(str(g), cv2.IMREAD_GRAYSCALE) > 127
        m = cv2.imread(str(mask_dir / f"{len(js):05d}.png"), cv2.IMREAD_GRAYSCALE)
        pred = cv2.resize(m, gt.shape[::-1], interpolation=cv2.INTER_NEAREST) > 127
        union = (pred | gt).sum()
        js.append(1.0 if union == 0 else float((pred & gt).sum() / union))
    return float(np.mean(js)), js


def run_clip(clip: str, backend: str, store: Path) -> dict:
    exe = Path(sys.executable).with_name("dshgs")
    name = f"davis-{clip}-{backend}"
    out = subprocess.run([str(exe), "run", str(data_root() / clip), "--name", name, "--artifacts", str(store),
                          "--until", "04_sfm", "--no-progress", "--set", f"sam2.backend={backend}"],
                         check=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True).stdout
    keys = dict(re.findall(r"^(\d\d_\w+)\s+([0-9a-f]{16})\s", out, re.M))
    # the stages' own seconds (their manifests): a re-run that finds them cached reports the same
    seconds = sum(json.loads((artifact(store, name, s, keys) / "manifest.json").read_text())["wall_seconds"]
                  for s in ("01_sam2", "02_roma", "03_classify", "04_sfm"))
    gt = data_root() / clip / "masks"
    a01 = artifact(store, name, "01_sam2", keys)
    j03, _ = mean_j(artifact(store, name, "03_classify", keys) / "masks", gt)
    j04, per_frame = mean_j(artifact(store, name, "04_sfm", keys) / "masks", gt)
    m01 = json.loads((a01 / "manifest.json").read_text())
    return {"clip": clip, "backend": m01["result"].get("backend", backend), "frames": len(per_frame),
            "J_final": j04, "J_two_view": j03, "J_worst_frame": min(per_frame),
            "seconds_01": round(m01["wall_seconds"], 1), "seconds_01_04": round(seconds, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=",".join(CLIPS))
    ap.add_argument("--backends", nargs="+", default=["auto"])
    ap.add_argument("--artifacts", default="/tmp/dshgs_final_masks")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "final_masks_davis.json"))
    a = ap.parse_args()
    if not data_root().is_dir():
        print(f"{data_root()} absent: set DSHGS_DATA to the shared data folder", file=sys.stderr)
        return 0
    rows = []
    for backend in a.backends:
        for clip in [c for c in a.clips.split(",") if c]:
            r = run_clip(clip, backend, Path(a.artifacts))
            print(json.dumps(r), flush=True)
            rows.append(r)
            summary = {b: float(np.mean([x["J_final"] for x in rows if x["backend"] == b]))
                       for b in sorted({x["backend"] for x in rows})}
            table = [{"stage": "04_sfm", "backend": x["backend"], "case": f"davis/{x['clip']} ({x['frames']} frames)",
                      "seconds": x["seconds_01_04"], "metric": "final J", "value": round(x["J_final"], 3),
                      "notes": f"two-view J {x['J_two_view']:.3f}, 01 {x['seconds_01']} s"} for x in rows]
            Path(a.out).write_text(json.dumps({"what": __doc__.splitlines()[0], "date": time.strftime("%Y-%m-%d %H:%M"),
                                               "mean_J_final": summary, "clips": rows, "table_rows": table},
                                              indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
