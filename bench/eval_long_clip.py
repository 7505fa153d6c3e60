"""Issue 20's long clip: a `dshgs synth` clip of 600 frames at 480x270 end to end with the
default (cpu) profile, then export and eval against its exact ground truth. Records the
minutes per stage and in total, each stage's peak memory, render and background PSNR,
masks J, and whether every input frame is in the export (mask, background, render and a
camera in cameras.json, with how each camera was found). Writes
bench/results/long_clip.json.

    .venv/bin/python bench/eval_long_clip.py [--frames 600] [--size 480x270] [--scene courtyard]

The issue asks <= 45 min on 2 cores, render PSNR >= 30 dB, every frame present.
"""
from __future__ import annotations

import argparse
import collections
import datetime as dt
import json
import os
import subprocess
from pathlib import Path

from eval_davis_e2e import DSHGS, ROOT, run_and_eval

BENCH_TIMEOUT_S = 4 * 3600


def export_coverage(out: Path, frames: int) -> dict:
    """Which input frames the export has: files per folder, cameras and their sources."""
    cover = {d: len(list((out / d).glob("*.png"))) for d in ("masks", "background", "render", "foreground")}
    cams = json.loads((out / "cameras.json").read_text())
    fr = cams.get("frames", [])
    cover["cameras"] = len(fr)
    cover["cameras_with_pose"] = sum(f.get("world_to_camera") is not None for f in fr)
    cover["pose_source"] = dict(collections.Counter(str(f.get("pose_source")) for f in fr))
    cover["every_frame"] = all(cover[d] == frames for d in ("masks", "background", "render")) \
        and cover["cameras_with_pose"] == frames
    return cover


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--size", default="480x270")
    ap.add_argument("--scene", default="courtyard")
    ap.add_argument("--work", default="/tmp/dshgs_long_clip")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "long_clip.json"))
    a = ap.parse_args()
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    src = work / f"{a.scene}_{a.frames}"
    if not (src / "frames").is_dir():
        subprocess.check_call(DSHGS + ["synth", a.scene, "--out", str(src), "--frames", str(a.frames),
                                       "--size", a.size])
    name = f"long-{a.scene}-{a.frames}"
    log = work / f"{name}.log"
    rec = run_and_eval(src, name, work / "artifacts", a.set, log, scene=a.scene, frames=a.frames, size=a.size)
    if rec.get("rc") == 0:
        rec["export"] = export_coverage(ROOT / "out" / name, a.frames)
        ev = json.loads((ROOT / "out" / name / "eval.json").read_text())
        rec["pose"] = {k: ev.get("pose", {}).get(k) for k in ("rot_err_deg", "ate_rel", "registered")}
    blob = {"what": __doc__.splitlines()[0], "date": dt.date.today().isoformat(),
            "machine": f"{os.cpu_count()} CPUs", "set": a.set, "run": rec,
            "table_rows": [{"stage": "e2e", "backend": "cpu profile", "device": "cpu",
                            "case": f"synth {a.scene} {a.size} x{a.frames}",
                            "seconds": round(60 * rec.get("total_minutes", rec["run_minutes"]), 1),
                            "peak_mb": max((v for v in (rec.get("stage_peak_mb") or {}).values() if v), default=None),
                            "metric": "render_psnr_gt_size", "value": rec.get("render_psnr_gt_size"),
                            "notes": f"masks J {rec.get('masks_J')}; every frame exported: "
                                     f"{(rec.get('export') or {}).get('every_frame')}"}]}
    Path(a.out).write_text(json.dumps(blob, indent=1))
    print(json.dumps({k: v for k, v in rec.items() if k != "log"}, indent=1))


if __name__ == "__main__":
    main()
