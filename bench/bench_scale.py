"""Scale benchmark (issue 20): the whole pipeline on `dshgs synth courtyard` clips at
several frame counts and sizes; wall time and peak memory of each stage; the exponent of
cost against frames (and against pixels) per stage, fitted in log-log.

    .venv/bin/python bench/bench_scale.py [--frames 12 24 48] [--size 160x90]
        [--sizes 160x90 320x180 --size-frames 24] [--steps-per-frame 5] [--tag small]
        [--until 04_sfm] [--keep] [--work KEPT_STORE --append]

`--until STAGE` stops each case after that stage (e.g. 01-04 only); `--tag ""` writes
bench/results/scale.json; `--append` keeps the runs already in that JSON (a case of the
same frames and size is replaced) and fits over all of them. The JSON is rewritten after every case, so a sweep stopped
part-way keeps what finished. 04's own split (extract / match / map / register seconds,
mapped frames) comes from its manifest.

Each stage runs as its own `dshgs run SOURCE --only STAGE` subprocess (upstream stages
cached in a scratch store), so its peak RSS is its own. Two numbers per stage: `seconds`
and `peak_mb` from the stage's manifest (the runner's own wall and peak RSS of the stage,
without the process start), and `process_seconds` / `process_cpu_seconds` (user + system) /
`process_peak_mb` of the whole subprocess (os.wait4); the fit of the CPU seconds is
`cpu_seconds`, steadier than wall time on a shared VM. The exponents are fitted on the manifest's numbers; at small
sizes the ~0.8 GB of an imported torch dominates every peak. 05 and 06 get a fixed budget per frame (static.steps_per_frame and
dynamic.steps_per_frame, without their step limits) so that their exponent is the per-frame cost; every other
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


def timed(cmd: list[str], env: dict, log: Path, cpu: list | None = None) -> tuple[float, float, int]:
    """(wall s, peak RSS MB, return code) of one subprocess; its CPU seconds (user + system)
    are appended to `cpu` when given: on a shared VM the steadier measure of cost, since time
    the host takes away (steal) stretches the wall clock but is not charged to the process."""
    t = time.perf_counter()
    with open(log, "a") as f:
        p = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
        _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    if cpu is not None:
        cpu.append(ru.ru_utime + ru.ru_stime)
    return time.perf_counter() - t, ru.ru_maxrss / 1024, p.returncode


def run_case(frames: int, size: str, spf: float, work: Path, env: dict, stages: list[str] = STAGES,
             prev: dict | None = None) -> dict:
    """One case; `prev` is its earlier row in the results JSON: a stage that this run finds
    cached in the store keeps that row's numbers (they measured the artifact it reuses)."""
    name = f"f{frames}_{size}"
    scene, store, log = work / name, work / "artifacts", work / f"{name}.log"
    wall, peak, rc = timed(DSHGS + ["synth", "courtyard", "--out", str(scene), "--frames", str(frames),
                                    "--size", size], env, log)
    if rc:
        raise RuntimeError(f"synth failed, see {log}")
    sets = ["--set", f"static.steps_per_frame={spf}", "--set", "static.min_iterations=1",
            "--set", "static.iterations=1000000", "--set", f"dynamic.steps_per_frame={spf}",
            "--set", "dynamic.min_iterations=1", "--set", "dynamic.iterations=1000000"
            ] if "05_static" in stages else []
    row = {"frames": frames, "size": size, "pixels": math.prod(int(v) for v in size.split("x")),
           "synth_seconds": round(wall, 2), "stages": {}}
    for st in stages:
        cpu: list[float] = []
        before = newest_manifest(store, name, st)
        wall, peak, rc = timed(DSHGS + ["run", str(scene), "--name", name, "--artifacts", str(store),
                                        "--only", st, "--no-progress"] + sets, env, log, cpu)
        if rc == 0 and before is not None and newest_manifest(store, name, st) == before \
                and prev and st in prev.get("stages", {}):
            row["stages"][st] = prev["stages"][st]
            print(f"{name} {st}: cached, keeps its measured {prev['stages'][st]['seconds']:.1f} s", flush=True)
            continue
        v = {"process_seconds": round(wall, 2), "process_cpu_seconds": round(cpu[0], 2),
             "process_peak_mb": round(peak, 1), "rc": rc}
        man = manifest(store, name, st)
        v["seconds"] = man.get("wall_seconds", v["process_seconds"])
        v["peak_mb"] = man.get("peak_rss_mb", v["process_peak_mb"])
        if st == "04_sfm":
            res = man.get("result") or man.get("counts") or {}
            t = res.get("timings_s") or {}
            v["split_s"] = {k: round(t[k], 2) for k in ("extract", "match", "motion", "map", "register")
                            if isinstance(t.get(k), (int, float))}
            v["mapped"], v["registered"] = res.get("mapped"), res.get("registered")
            v["interpolated"] = res.get("interpolated")
            if rc == 0:
                v["pose"] = pose_by_source(store, name, scene)
        if st in ("05_static", "06_dynamic"):  # what the time bought: model size, PSNR, steps
            v["result"] = man.get("result") or man.get("counts") or {}
        row["stages"][st] = v
        print(f"{name} {st}: {v['seconds']:.1f} s ({wall:.1f} s process), {v['peak_mb']:.0f} MB, rc {rc}",
              flush=True)
        if rc:
            row["failed"] = f"{st} (log tail: {log.read_text()[-800:]})"
            break
    return row


def pose_by_source(store: Path, name: str, scene: Path) -> dict:
    """04's cameras against the synth ground truth (Sim3-aligned, as `dshgs eval`): the
    mean / max rotation error (deg) and the max centre error over the trajectory length,
    per pose_source (sfm / registered / interpolated)."""
    sys.path.insert(0, str(ROOT / "lib"))
    import numpy as np

    from dshgs.eval.pose import pose_errors

    found = sorted((store / name).glob("*04_sfm*/*/cameras.json"), key=lambda f: f.stat().st_mtime)
    if not found:
        return {}
    est = json.loads(found[-1].read_text())["frames"]
    gt = json.loads((scene / "cameras.json").read_text())["frames"]
    err = pose_errors([f["world_to_camera"] for f in est], [f["world_to_camera"] for f in gt])
    T = [np.asarray(f["world_to_camera"]) for f in gt]
    c = np.array([-t[:3, :3].T @ t[:3, 3] for t in T])
    length = float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum())
    out = {"rot_err_deg": err["rot_err_deg"], "ate_rel": err["ate_rel"]}
    for src in ("sfm", "registered", "interpolated"):
        k = [i for i, f in enumerate(est) if f.get("pose_source") == src
             and err["per_frame_rot_err_deg"][i] is not None]
        if k:
            rot = [err["per_frame_rot_err_deg"][i] for i in k]
            out[src] = {"frames": len(k), "rot_err_deg_mean": round(float(np.mean(rot)), 4),
                        "rot_err_deg_max": round(float(np.max(rot)), 4),
                        "centre_err_max_rel": round(max(err["per_frame_centre_err"][i] for i in k) / length, 5)}
    return out


def newest_manifest(store: Path, name: str, stage: str) -> Path | None:
    """The newest manifest.json of `stage` for dataset `name` in the scratch store."""
    found = sorted((store / name).glob(f"*{stage}*/*/manifest.json"), key=lambda f: f.stat().st_mtime)
    return found[-1] if found else None


def manifest(store: Path, name: str, stage: str) -> dict:
    """The newest manifest of `stage` for dataset `name` ({} if none)."""
    f = newest_manifest(store, name, stage)
    return json.loads(f.read_text()) if f is not None else {}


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
    for st in [s for s in STAGES if any(s in r["stages"] for r in rows)]:
        ok = [r for r in rows if r["stages"].get(st, {}).get("rc") == 0]
        out[st] = {"seconds": exponent([r[key] for r in ok], [r["stages"][st]["seconds"] for r in ok]),
                   "peak_mb": exponent([r[key] for r in ok], [r["stages"][st]["peak_mb"] for r in ok])}
        cpu = [r for r in ok if "process_cpu_seconds" in r["stages"][st]]
        if len(cpu) == len(ok):
            out[st]["cpu_seconds"] = exponent([r[key] for r in cpu],
                                              [r["stages"][st]["process_cpu_seconds"] for r in cpu])
    return out


def local_exponents(rows: list[dict]) -> dict:
    """Per stage, the slope of log seconds against log frames between consecutive frame
    counts ("25-50": ...): where the cost bends (e.g. once 04 maps a fixed budget)."""
    out = {}
    for st in [s for s in STAGES if any(s in r["stages"] for r in rows)]:
        ok = [r for r in rows if r["stages"].get(st, {}).get("rc") == 0]
        out[st] = {f"{a['frames']}-{b['frames']}": exponent([a["frames"], b["frames"]],
                                                            [a["stages"][st]["seconds"], b["stages"][st]["seconds"]])
                   for a, b in zip(ok, ok[1:])}
    return out


def plot(path: Path, rows: list[dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for st in STAGES:
        ok = [r for r in rows if r["stages"].get(st, {}).get("rc") == 0]
        if ok:
            ax[0].loglog([r["frames"] for r in ok], [r["stages"][st]["seconds"] for r in ok], "o-", label=st)
            ax[1].loglog([r["frames"] for r in ok], [r["stages"][st]["peak_mb"] for r in ok], "o-", label=st)
    ax[0].set(xlabel="frames", ylabel="wall s", title=title)
    ax[1].set(xlabel="frames", ylabel="peak RSS MB")
    frames = sorted({r["frames"] for r in rows})
    for a in ax:  # the measured frame counts as plain ticks (log axes' minor labels overlap)
        a.set_xticks(frames, [str(f) for f in frames])
        a.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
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
    ap.add_argument("--tag", default="small", help='results go to scale_<tag>.json ("" : scale.json)')
    ap.add_argument("--until", default=STAGES[-1], choices=STAGES, help="last stage of each case")
    ap.add_argument("--append", action="store_true", help="keep the runs already in the results JSON")
    ap.add_argument("--note", default="", help="kept in the JSON (what ran, what did not)")
    ap.add_argument("--keep", action="store_true", help="keep the scratch store (its path is printed) to "
                    "profile a stage on it afterwards")
    ap.add_argument("--work", default="", help="a kept scratch store to run in (implies --keep): the stages whose "
                    "code and inputs did not change are cached there and keep their measured numbers, so after a "
                    "change to one stage only it and those after it run again")
    a = ap.parse_args()
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", PYTHONPATH=str(ROOT / "lib"))
    stages = STAGES[:STAGES.index(a.until) + 1]
    work = Path(a.work) if a.work else Path(tempfile.mkdtemp(prefix="dshgs-scale-"))
    a.keep = a.keep or bool(a.work)
    by_frames, by_pixels = [], []
    old = RESULTS / f"{'scale_' + a.tag if a.tag else 'scale'}.json"
    if a.append and old.is_file():
        prev = json.loads(old.read_text())
        by_frames, by_pixels = prev.get("runs_by_frames", []), prev.get("runs_by_pixels", [])
        if prev.get("note") and not a.note:
            a.note = prev["note"]
    try:
        for f in a.frames:
            by_frames = _replace(by_frames, run_case(f, a.size, a.steps_per_frame, work, env, stages,
                                                     _row(by_frames, f, a.size)))
            write(a, by_frames, by_pixels, stages)
        for s in a.sizes:
            # the frame series' case of the same frames and size is the same run: not repeated
            row = _row(by_frames, a.size_frames, s) or run_case(a.size_frames, s, a.steps_per_frame, work, env,
                                                                stages, _row(by_pixels, a.size_frames, s))
            by_pixels = _replace(by_pixels, row)
            write(a, by_frames, by_pixels, stages)
    finally:
        if a.keep:
            print(f"scratch store kept: {work}", flush=True)
        else:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(fits(by_frames, "frames"), indent=1))


def _row(rows: list[dict], frames: int, size: str) -> dict | None:
    return next((r for r in rows if (r["frames"], r["size"]) == (frames, size)), None)


def _replace(rows: list[dict], row: dict) -> list[dict]:
    """rows with `row` in place of any of the same frames and size, sorted by frames, pixels."""
    rows = [r for r in rows if (r["frames"], r["size"]) != (row["frames"], row["size"])] + [row]
    return sorted(rows, key=lambda r: (r["frames"], r["pixels"]))


def write(a, by_frames: list[dict], by_pixels: list[dict], stages: list[str]) -> None:
    """bench/results/scale[_tag].json and .png from the cases so far."""
    table = []
    seen = {(r["frames"], r["size"]) for r in by_frames}  # the pixel series shares one case with it
    for r in by_frames + [r for r in by_pixels if (r["frames"], r["size"]) not in seen]:
        for st, v in r["stages"].items():
            table.append({"stage": st, "backend": "cpu profile", "case": f"synth courtyard {r['size']}, {r['frames']} frames",
                          "seconds": v["seconds"], "peak_mb": v["peak_mb"],
                          "notes": (f"05/06 at {a.steps_per_frame:g} steps per frame; " if "05_static" in stages
                                    else "") + f"tag {a.tag or '-'}"})
    blob = {"date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "machine": f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f} at the end (shared)",
            "note": a.note,
            "settings": {"frames": sorted({r["frames"] for r in by_frames}), "size": a.size, "sizes": a.sizes, "size_frames": a.size_frames,
                         "steps_per_frame": a.steps_per_frame, "profile": "cpu", "stages": stages},
            "exponent_vs_frames": fits(by_frames, "frames"),
            "local_exponents_vs_frames": local_exponents(by_frames),
            "exponent_vs_pixels": fits(by_pixels, "pixels") if len(by_pixels) > 1 else None,
            "runs_by_frames": by_frames, "runs_by_pixels": by_pixels, "table_rows": table}
    stem = f"scale_{a.tag}" if a.tag else "scale"
    out = RESULTS / f"{stem}.json"
    out.write_text(json.dumps(blob, indent=2) + "\n")
    if by_frames:
        plot(RESULTS / f"{stem}.png", by_frames, f"synth courtyard {a.size}")
    print(f"wrote {out}", flush=True)


if __name__ == "__main__":
    main()
