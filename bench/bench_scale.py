"""Scale benchmark (issue 20): the whole pipeline on `dshgs synth courtyard` clips at
several frame counts and sizes; wall time and peak memory of each stage; the exponent of
cost against frames (and against pixels) per stage, fitted in log-log.

    .venv/bin/python bench/bench_scale.py [--frames 12 24 48] [--size 160x90]
        [--sizes 160x90 320x180 --size-frames 24] [--steps-per-frame 5] [--tag small]

Each stage runs as its own `dshgs run SOURCE --only STAGE` subprocess (upstream stages
cached in a scratch store), so its peak RSS is its own. Two numbers per stage: `seconds`
and `peak_mb` from the stage's manifest (the runner's own wall and peak RSS of the stage,
without the process start), and `process_seconds` / `process_peak_mb` of the whole
subprocess (os.wait4). The exponents are fitted on the manifest's numbers; at small
sizes the ~0.8 GB of an imported torch dominates every peak. 05 and 06 get a fixed budget per frame (static.steps_per_frame; dynamic.iterations
= steps-per-frame x frames) so that their exponent is the per-frame cost; every other
param is the cpu profile's. The issue's sizes (25-400 frames at 480x270; 50 frames at
256/480/960 px) take hours on 2 cores: the default here is a small run, and the JSON
says which settings ran. Results: bench/results/scale_<tag>.json (table_rows) and
scale_<tag>.png. Timings are of a shared 2-core machine: noisy.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
BENCH_TIMEOUT_S = 1800
STAGES = ["source", "01_sam2", "02_roma", "03_classify", "04_sfm", "05_static", "06_dynamic"]
DSHGS = [sys.executable, "-m", "dshgs.cli"]


def timed(cmd: list[str], env: dict, log: Path) -> tuple[float, float, int]:
    """(wall s, peak RSS MB, return code) of one subprocess."""
    t = time.perf_counter()
    with open(log, "a") as f:
        p = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
        _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    return time.perf_counter() - t, ru.ru_maxrss / 1024, p.returncode


def run_case(frames: int, size: str, spf: float, work: Path, env: dict) -> dict:
    name = f"f{frames}_{size}"
    scene, store, log = work / name, work / "artifacts", work / f"{name}.log"
    wall, peak, rc = timed(DSHGS + ["synth", "courtyard", "--out", str(scene), "--frames", str(frames),
                                    "--size", size], env, log)
    if rc:
        raise RuntimeError(f"synth failed, see {log}")
    sets = ["--set", f"static.steps_per_frame={spf}", "--set", "static.min_iterations=1",
            "--set", "static.iterations=1000000", "--set", f"dynamic.iterations={max(1, round(spf * frames))}"]
    row = {"frames": frames, "size": size, "pixels": math.prod(int(v) for v in size.split("x")),
           "synth_seconds": round(wall, 2), "stages": {}}
    for st in STAGES:
        wall, peak, rc = timed(DSHGS + ["run", str(scene), "--name", name, "--artifacts", str(store),
                                        "--only", st, "--no-progress"] + sets, env, log)
        v = {"process_seconds": round(wall, 2), "process_peak_mb": round(peak, 1), "rc": rc}
        man = manifest(store, name, st)
        v["seconds"] = man.get("wall_seconds", v["process_seconds"])
        v["peak_mb"] = man.get("peak_rss_mb", v["process_peak_mb"])
        row["stages"][st] = v
        print(f"{name} {st}: {v['seconds']:.1f} s ({wall:.1f} s process), {v['peak_mb']:.0f} MB, rc {rc}",
              flush=True)
        if rc:
            row["failed"] = f"{st} (log tail: {log.read_text()[-800:]})"
            break
    return row


def manifest(store: Path, name: str, stage: str) -> dict:
    """The newest manifest.json of `stage` for dataset `name` in the scratch store ({} if none)."""
    found = sorted((store / name).glob(f"*{stage}*/*/manifest.json"), key=lambda f: f.stat().st_mtime)
    return json.loads(found[-1].read_text()) if found else {}


def exponent(xs: list[float], ys: list[float]) -> float | None:
    """Least-squares slope of log y against log x (None with fewer than 2 points)."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x > 0 and y > 0]
    if len(pts) < 2:
        return None
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    return round(sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx, 3) if sxx > 0 else None


def fits(rows: list[dict], key: str) -> dict:
    out = {}
    for st in STAGES:
        ok = [r for r in rows if r["stages"].get(st, {}).get("rc") == 0]
        out[st] = {"seconds": exponent([r[key] for r in ok], [r["stages"][st]["seconds"] for r in ok]),
                   "peak_mb": exponent([r[key] for r in ok], [r["stages"][st]["peak_mb"] for r in ok])}
    return out


def plot(path: Path, rows: list[dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for st in STAGES:
        ok = [r for r in rows if r["stages"].get(st, {}).get("rc") == 0]
        if ok:
            ax[0].loglog([r["frames"] for r in ok], [r["stages"][st]["seconds"] for r in ok], "o-", label=st)
            ax[1].loglog([r["frames"] for r in ok], [r["stages"][st]["peak_mb"] for r in ok], "o-", label=st)
    ax[0].set(xlabel="frames", ylabel="wall s", title=title)
    ax[1].set(xlabel="frames", ylabel="peak RSS MB")
    ax[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, nargs="+", default=[12, 24, 48])
    ap.add_argument("--size", default="160x90", help="size of the frame-count series")
    ap.add_argument("--sizes", nargs="*", default=[], help="sizes of the pixel series (optional)")
    ap.add_argument("--size-frames", type=int, default=24, help="frames of the pixel series")
    ap.add_argument("--steps-per-frame", type=float, default=5)
    ap.add_argument("--tag", default="small")
    ap.add_argument("--note", default="", help="kept in the JSON (what ran, what did not)")
    a = ap.parse_args()
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", PYTHONPATH=str(ROOT / "lib"))
    work = Path(tempfile.mkdtemp(prefix="dshgs-scale-"))
    try:
        by_frames = [run_case(f, a.size, a.steps_per_frame, work, env) for f in a.frames]
        by_pixels = [run_case(a.size_frames, s, a.steps_per_frame, work, env) for s in a.sizes]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    table = []
    for r in by_frames + by_pixels:
        for st, v in r["stages"].items():
            table.append({"stage": st, "backend": "cpu profile", "case": f"synth courtyard {r['size']}, {r['frames']} frames",
                          "seconds": v["seconds"], "peak_mb": v["peak_mb"],
                          "notes": f"05/06 at {a.steps_per_frame:g} steps per frame; tag {a.tag}"})
    blob = {"date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "machine": f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f} at the end (shared)",
            "note": a.note,
            "settings": {"frames": a.frames, "size": a.size, "sizes": a.sizes, "size_frames": a.size_frames,
                         "steps_per_frame": a.steps_per_frame, "profile": "cpu"},
            "exponent_vs_frames": fits(by_frames, "frames"),
            "exponent_vs_pixels": fits(by_pixels, "pixels") if len(by_pixels) > 1 else None,
            "runs_by_frames": by_frames, "runs_by_pixels": by_pixels, "table_rows": table}
    out = RESULTS / f"scale_{a.tag}.json"
    out.write_text(json.dumps(blob, indent=2) + "\n")
    plot(RESULTS / f"scale_{a.tag}.png", by_frames, f"synth courtyard {a.size}")
    print(json.dumps(blob["exponent_vs_frames"], indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
