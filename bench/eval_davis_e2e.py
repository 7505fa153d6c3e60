"""Issue 20's real clips: every DAVIS clip in shared/ end to end with the default (cpu)
profile at 480 px, then `dshgs export` and `dshgs eval` against DAVIS's masks. Per clip:
wall minutes per stage and in total, render PSNR at the processing size (06's metrics.json:
mean and worst frame, static and dynamic pixels), 05's held-out PSNR, the Gaussian counts,
masks J, and the render PSNR at the GT size. Writes bench/results/davis_e2e_all.json after
every clip (a sweep stopped part-way keeps what finished).

    .venv/bin/python bench/eval_davis_e2e.py [--clips blackswan,dog] [--artifacts artifacts]
        [--set static.iterations=4000 ...]

The issue asks mean >= 28 dB at the processing size, >= 24 dB on the worst frame and
<= 20 min per clip on 2 cores.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCH_TIMEOUT_S = 7200  # 8 clips of 10-15 min each on 2 cores
CLIPS = ["blackswan", "bmx-trees", "breakdance", "camel", "car-roundabout", "car-shadow", "dog",
         "horsejump-high"]
DSHGS = [sys.executable, "-m", "dshgs.cli"]


STAGE_LINE = re.compile(r"^(source|\d\d_\w+)\s+([0-9a-f]{16})\s")


def _run_keys(log: Path) -> dict[str, str]:
    """stage -> the artifact key this run used, from the runner's closing table (a cached
    stage is listed with the key it reused, so an older artifact of other params in the
    same store is never read by mistake)."""
    keys = {}
    for line in log.read_text().splitlines():
        m = STAGE_LINE.match(line)
        if m:
            keys[m.group(1)] = m.group(2)
    return keys


def manifest_field(store: Path, keys: dict[str, str], field: str) -> dict:
    """stage -> one field of its manifest (wall_seconds, peak_rss_mb), None where unread."""
    out = {}
    for stage, key in keys.items():
        try:
            m = json.loads((store / stage / key / "manifest.json").read_text())
            out[stage] = round(float(m[field]), 1)
        except (OSError, ValueError, KeyError, TypeError):
            out[stage] = None
    return out


def _r(v, n: int):
    return None if v is None else round(float(v), n)


def _commit() -> str:
    """The checkout's commit (a table merged over sessions says which code gave each row)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout.strip()
        # results files are what this script writes: they do not make the code dirty
        dirty = subprocess.run(["git", "--no-optional-locks", "status", "--porcelain", "--untracked-files=no",
                                "--", ".", ":!bench/results"], cwd=ROOT,
                               capture_output=True, text=True).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def run_clip(clip: str, data: Path, artifacts: Path, sets: list[str], log_dir: Path) -> dict:
    return run_and_eval(data / clip, f"davis-{clip}", artifacts, sets, log_dir / f"{clip}.log", clip=clip)


def run_and_eval(source: Path, name: str, artifacts: Path, sets: list[str], log: Path, **tags) -> dict:
    """`dshgs run` (cpu profile) + export + eval against the source's own ground truth;
    the record of one run (shared with bench/eval_masks_downstream.py)."""
    extra = [a for s in sets for a in ("--set", s)]
    t0 = time.perf_counter()
    with open(log, "w") as f:
        rc = subprocess.call(DSHGS + ["run", str(source), "--name", name, "--profile", "cpu",
                                      "--artifacts", str(artifacts)] + extra, stdout=f, stderr=subprocess.STDOUT)
    run_s = time.perf_counter() - t0
    rec = {**tags, "rc": rc, "run_minutes": round(run_s / 60, 2), "log": str(log),
           "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="minutes"), "commit": _commit()}
    if rc != 0:
        rec["error"] = log.read_text().strip().splitlines()[-1:]
        return rec
    store = artifacts / name
    keys = _run_keys(log)
    rec["stage_seconds"] = manifest_field(store, keys, "wall_seconds")
    rec["stage_peak_mb"] = manifest_field(store, keys, "peak_rss_mb")
    # a cached stage counts as it ran: the clip's cost, whatever this run had to redo
    rec["stage_minutes"] = _stage_minutes(rec)
    m6 = json.loads((store / "06_dynamic" / keys["06_dynamic"] / "metrics.json").read_text())
    m5 = json.loads((store / "05_static" / keys["05_static"] / "metrics.json").read_text())
    per = [p for p in (m6.get("per_frame") or {}).get("psnr", []) if p is not None]
    rec.update({"frames": len(per) or None, "render_psnr": m6.get("psnr"),
                "render_psnr_worst_frame": min(per) if per else None,
                "render_psnr_static": m6.get("psnr_static"), "render_psnr_dynamic": m6.get("psnr_dynamic"),
                "static_holdout_psnr": (m5.get("holdout") or {}).get("psnr"), "static_steps": m5.get("steps"),
                "static_gaussians": m5.get("gaussians"), "dynamic_gaussians": m6.get("dynamic_gaussians"),
                "dynamic_trained": m6.get("trained")})
    out = ROOT / "out" / name
    with open(log, "a") as f:
        subprocess.call(DSHGS + ["export", name, "--out", str(out), "--artifacts", str(artifacts)],
                        stdout=f, stderr=subprocess.STDOUT)
        subprocess.call(DSHGS + ["eval", str(out), "--gt", str(source), "--json", str(out / "eval.json")],
                        stdout=f, stderr=subprocess.STDOUT)
    # the export is planned with the code of now: if it changed during the run (a checkout
    # edited under a running bench) the export holds other keys' layers or 03's masks
    # standing in for 04's (dog's row of 2026-12-23: J 0.744 of 03's masks for 04's 0.626)
    try:
        src = json.loads((out / "summary.json").read_text()).get("exported", {})
    except (OSError, ValueError):
        src = {}
    if not (str(src.get("masks", "")).startswith("04_sfm") and str(src.get("render", "")).startswith("06_dynamic")):
        rec["eval_error"] = f"the export is not this run's (masks from {src.get('masks')}, render from " \
                            f"{src.get('render')}): the code changed during the run; run the clip again"
        rec["total_minutes"] = round((time.perf_counter() - t0) / 60, 2)
        return rec
    try:
        ev = json.loads((out / "eval.json").read_text())
        rec.update({"masks_J": ev["masks"]["J"], "masks_precision": ev["masks"].get("precision"),
                    "masks_recall": ev["masks"].get("recall"), "render_psnr_gt_size": ev["render"]["psnr"]})
        rec["background_psnr"] = (ev.get("background") or {}).get("psnr")
        rec["background_psnr_static"] = (ev.get("background") or {}).get("psnr_static")
        rec["render_regions"] = ev["render"].get("regions")  # where the render's error lives
    except (OSError, KeyError, ValueError):
        rec["eval_error"] = "no eval.json (see the log)"
    rec["total_minutes"] = round((time.perf_counter() - t0) / 60, 2)
    return rec


def _stage_minutes(rec: dict) -> float:
    """Minutes of stage work of a clip's record (rows before stage_minutes: from stage_seconds)."""
    if rec.get("stage_minutes") is not None:
        return rec["stage_minutes"]
    return round(sum(v for v in (rec.get("stage_seconds") or {}).values() if v) / 60, 2)


def summarize(blob: dict) -> None:
    """The summary over the clips and the rows of bench/results/README.md, from blob["clips"]."""
    clips = blob.get("clips", {})
    done = [c for c in clips.values() if c.get("render_psnr") is not None]
    if done:
        blob["summary"] = {
            "clips": len(done),
            "mean_render_psnr": round(sum(c["render_psnr"] for c in done) / len(done), 2),
            "worst_frame_psnr": round(min(c["render_psnr_worst_frame"] for c in done), 2),
            "max_stage_minutes": max(_stage_minutes(c) for c in done)}
    blob["table_rows"] = [{"stage": "e2e", "backend": "cpu profile", "case": f"DAVIS {c['clip']} 480 px",
                           "seconds": round(60 * _stage_minutes(c), 1),
                           "metric": "render_psnr", "value": c.get("render_psnr"),
                           "notes": f"worst frame {_r(c.get('render_psnr_worst_frame'), 2)}; masks J "
                                    f"{_r(c.get('masks_J'), 3)}; code {c.get('commit', 'of 2026-12-18')}",
                           "device": "cpu"} for c in clips.values()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=",".join(CLIPS))
    ap.add_argument("--artifacts", default=str(ROOT / "artifacts"))
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "davis_e2e_all.json"))
    a = ap.parse_args()
    data = Path(os.environ.get("DSHGS_DATA", ROOT.parent / "shared" / "data")) / "davis"
    if not data.is_dir():
        raise SystemExit(f"no DAVIS data at {data} (set DSHGS_DATA)")
    log_dir = Path(os.environ.get("DSHGS_E2E_LOGS", "/tmp/dshgs_davis_e2e"))  # one per concurrent sweep
    log_dir.mkdir(parents=True, exist_ok=True)
    out_path = Path(a.out)
    blob = json.loads(out_path.read_text()) if out_path.is_file() else {}
    blob.update({"what": __doc__.splitlines()[0], "date": dt.date.today().isoformat(), "set": a.set,
                 "machine": f"{os.cpu_count()} CPUs"})
    clips = blob.setdefault("clips", {})
    for clip in a.clips.split(","):
        print(f"{clip}: running", flush=True)
        rec = run_clip(clip, data, Path(a.artifacts), a.set, log_dir)
        clips[clip] = rec
        summarize(blob)
        out_path.write_text(json.dumps(blob, indent=1))
        print(f"{clip}: {json.dumps({k: v for k, v in rec.items() if k not in ('log', 'stage_seconds')})}", flush=True)


if __name__ == "__main__":
    main()
