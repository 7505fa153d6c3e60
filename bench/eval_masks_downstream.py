"""Issue 18's downstream effect: what the verified masks (04's multi-view test, the default)
do to the layers, against 03's two-view masks (`--set sfm.verify=false`), on synth scenes
with exact ground truth. Per scene and per mask source: masks J, background PSNR (all
pixels and static pixels), render PSNR (`dshgs eval`), and the minutes of the run. Both runs
share one store, so 01-03 run once per scene. Writes bench/results/masks_downstream.json
after every run.

    .venv/bin/python bench/eval_masks_downstream.py [--scenes courtyard,parallel]
        [--frames 40] [--size 384x216] [--set static.iterations=1500 ...]
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import subprocess
import sys
from pathlib import Path

from eval_davis_e2e import DSHGS, ROOT, run_and_eval

BENCH_TIMEOUT_S = 5400  # 2 scenes x 2 mask sources x 10-15 min on 2 cores
MASKS = {"verified": [], "two_view": ["sfm.verify=false"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="courtyard,parallel")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--size", default="384x216")
    ap.add_argument("--work", default="/tmp/dshgs_masks_downstream")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "masks_downstream.json"))
    a = ap.parse_args()
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    out_path = Path(a.out)
    # scenes run before (another --scenes) are kept, each with the commit it ran at
    blob = json.loads(out_path.read_text()) if out_path.is_file() else {}
    blob.update({"what": __doc__.splitlines()[0], "date": dt.date.today().isoformat(), "set": a.set,
                 "machine": f"{os.cpu_count()} CPUs", "frames": a.frames, "size": a.size})
    blob.setdefault("scenes", {})
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=ROOT).stdout.strip()
    for scene in a.scenes.split(","):
        src = work / scene
        if not (src / "frames").is_dir():
            subprocess.check_call(DSHGS + ["synth", scene, "--out", str(src), "--frames", str(a.frames),
                                           "--size", a.size])
        for masks, sets in MASKS.items():
            print(f"{scene} / {masks}: running", flush=True)
            rec = run_and_eval(src, f"{scene}-{masks}", work / "artifacts", a.set + sets,
                               work / f"{scene}-{masks}.log", scene=scene, masks=masks, commit=commit)
            blob["scenes"].setdefault(scene, {})[masks] = rec
            blob["table_rows"] = [
                {"stage": "pipeline", "backend": f"{r['masks']} masks", "device": "cpu",
                 "case": f"synth {r['scene']} {a.size} x{a.frames}", "seconds": round(60 * r.get("total_minutes", r["run_minutes"]), 1),
                 "metric": metric, "value": r.get(metric), "notes": f"masks J {r.get('masks_J')}"}
                for s in blob["scenes"].values() for r in s.values()
                for metric in ("background_psnr", "render_psnr_gt_size")]
            out_path.write_text(json.dumps(blob, indent=1))
            print(f"{scene} / {masks}: " + json.dumps({k: rec.get(k) for k in (
                "rc", "masks_J", "background_psnr", "background_psnr_static", "render_psnr_gt_size",
                "render_psnr", "total_minutes")}), flush=True)


if __name__ == "__main__":
    sys.exit(main())
