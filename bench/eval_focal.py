"""Poses and focal length from video frames alone (issue 42): synth scenes rendered with a
known lens, given to the pipeline as a plain folder of frames (no intrinsics), run through
04_sfm; the recovered cameras against the exact ground truth.

    .venv/bin/python bench/eval_focal.py                        # street at 0.6 / 0.8, courtyard at 0.6, fox, kitti
    .venv/bin/python bench/eval_focal.py --cases street:0.6 --frames 24
    .venv/bin/python bench/eval_focal.py --cases fox kitti     # real: $DSHGS_DATA's fox and KITTI frames

Real cases (fox: 50 photos around an object, 480 px; KITTI: the 4 shared frames of sequence
06, 480 px) run twice: intrinsics withheld (the images alone) and given (`source.focal` at
the true focal, principal point at the centre); the ask is the focal within 5 % and the
rotation error within 1.5 x of the run given it.

Per case: frames registered (and how: cameras.json's pose_source and confidence), K_source,
the focal error (04's K against the truth) and 03's self-calibrated focal, rotation error
and ATE after a Sim3 alignment (dshgs.eval.pose), and the seconds of 01-04. Writes
bench/results/focal.json.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCH_TIMEOUT_S = 3600
CASES = ("street:0.6", "street:0.8", "courtyard:0.6", "fox", "kitti")
DATA = Path(os.environ.get("DSHGS_DATA", ROOT.parent / "shared" / "data"))


def dshgs(*args: str) -> None:
    exe = Path(sys.executable).with_name("dshgs")
    subprocess.run([str(exe), *args, "--no-progress"] if args[0] == "run" else [str(exe), *args],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def artifact(store: Path, name: str, stage: str) -> Path:
    return next(p for p in (store / name / stage).iterdir() if (p / "manifest.json").is_file())


def run_case(scene: str, focal: float, frames: int, size: str, work: Path) -> dict:
    from dshgs import io
    from dshgs.eval.pose import pose_errors

    gt_dir = work / f"{scene}_{focal}"
    dshgs("synth", scene, "--out", str(gt_dir), "--frames", str(frames), "--size", size, "--focal", str(focal))
    src = work / f"{scene}_{focal}_frames"  # the frames alone: what a casual video gives
    shutil.copytree(gt_dir / "frames", src)
    store, name = work / "art", f"{scene}-{focal}"
    t0 = time.perf_counter()
    dshgs("run", str(src), "--name", name, "--artifacts", str(store), "--until", "04_sfm")
    seconds = time.perf_counter() - t0
    est = io.read_json(artifact(store, name, "04_sfm") / "cameras.json")
    gt = io.read_json(gt_dir / "cameras.json")
    err = pose_errors([f["world_to_camera"] for f in est["frames"]], [f["world_to_camera"] for f in gt["frames"]])
    scores = io.read_json(artifact(store, name, "03_classify") / "scores.json")
    calib = scores.get("focal_self_calibration") or {}
    f_true = float(gt["K"][0][0])
    srcs = [f.get("pose_source") for f in est["frames"]]
    conf = [f.get("confidence") for f in est["frames"]]
    return {"scene": scene, "focal_x_width": focal, "frames": len(est["frames"]), "size": size,
            "registered_sfm": srcs.count("sfm"), "registered_after": srcs.count("registered"),
            "interpolated": srcs.count("interpolated"), "weak": conf.count("weak"),
            "K_source": est.get("K_source"), "focal_true_px": f_true, "focal_px": float(est["K"][0][0]),
            "focal_rel_err": float(est["K"][0][0]) / f_true - 1.0,
            "focal_rel_sigma": _focal_info(store, name).get("rel_sigma"),
            "focal_03_px": calib.get("focal"), "focal_03_reason": calib.get("reason"),
            "rot_err_deg": err["rot_err_deg"], "ate_rel": err["ate_rel"], "seconds_01_04": round(seconds, 1)}


def _focal_info(store: Path, name: str) -> dict:
    """registration.json's camera.focal (the focal profile; {} when the focal was given)."""
    from dshgs import io

    reg = io.read_json(artifact(store, name, "04_sfm") / "registration.json")
    return reg.get("camera", {}).get("focal") or {}


def real_case(which: str, work: Path) -> dict:
    """fox or kitti, withheld and given: focal error, rotation error, ATE, seconds."""
    import numpy as np

    from dshgs import io
    from dshgs.eval.pose import pose_errors
    from dshgs.match.accuracy import kitti_world_to_camera

    src = work / f"{which}_frames"
    src.mkdir(parents=True, exist_ok=True)
    if which == "fox":
        root = DATA / "fox"
        if not (root / "transforms.json").is_file():
            return {"scene": which, "skipped": f"{root} absent (set DSHGS_DATA)"}
        tj = io.read_json(root / "transforms.json")
        c2w = {Path(f["file_path"]).stem: np.asarray(f["transform_matrix"]) for f in tj["frames"]}
        for p in sorted((root / "images").glob("*.jpg")):
            shutil.copy(p, src / p.name)
        gl_to_cv = np.diag([1.0, -1.0, -1.0, 1.0])
        names = sorted(p.stem for p in src.iterdir())
        gt = [np.linalg.inv(c2w[n] @ gl_to_cv) for n in names]
        f_ratio = float(tj["fl_x"]) / max(float(tj["w"]), float(tj["h"]))
    else:
        root = DATA / "kitti06"
        if not (root / "06.txt").is_file():
            return {"scene": which, "skipped": f"{root} absent (set DSHGS_DATA)"}
        poses = np.loadtxt(root / "06.txt")
        ks = (12, 13, 14, 17)
        for k in ks:
            shutil.copy(root / f"kitti06-{k}-color.png", src / f"{k:05d}.png")
        gt = [kitti_world_to_camera(poses[k]) for k in ks]
        f_ratio = 707.0912 / 1226.0
    out = {"scene": which, "frames": len(gt), "focal_true_x_side": round(f_ratio, 4)}
    store = work / "art"
    for how, extra in (("withheld", ()), ("given", ("--set", f"source.focal={f_ratio:.6f}"))):
        name = f"{which}-{how}"
        t0 = time.perf_counter()
        dshgs("run", str(src), "--name", name, "--artifacts", str(store), "--until", "04_sfm", *extra)
        seconds = time.perf_counter() - t0
        est = io.read_json(artifact(store, name, "04_sfm") / "cameras.json")
        by_name = {Path(f["file"]).name: f["world_to_camera"] for f in est["frames"]}
        err = pose_errors([f["world_to_camera"] for f in est["frames"]], gt)
        side = max(est["width"], est["height"])
        focal = _focal_info(store, name)
        out[how] = {"K_source": est.get("K_source"), "focal_x_side": round(est["K"][0][0] / side, 4),
                    "focal_rel_err": est["K"][0][0] / side / f_ratio - 1.0,
                    "focal_rel_sigma": focal.get("rel_sigma"), "focal_determined": focal.get("determined"),
                    "registered_sfm": [f.get("pose_source") for f in est["frames"]].count("sfm"),
                    "rot_err_deg": err["rot_err_deg"], "ate_rel": err["ate_rel"],
                    "seconds_01_04": round(seconds, 1), "frames_posed": len(by_name)}
        print(json.dumps({"case": name, **out[how]}), flush=True)
    out["rot_err_ratio_withheld_vs_given"] = (out["withheld"]["rot_err_deg"] /
                                             max(out["given"]["rot_err_deg"], 1e-9))
    return out


def table_rows(rows: list[dict], real: list[dict]) -> list[dict]:
    """bench/results/README.md rows: the focal error (%) as the value, rotation and ATE in notes."""
    out = [{"stage": "04_sfm", "backend": "sift", "case": f"synth {r['scene']} f={r['focal_x_width']}w "
            f"{r['frames']}x{r['size']}, K unknown", "seconds": r["seconds_01_04"], "metric": "focal error %",
            "value": round(100 * r["focal_rel_err"], 2),
            "notes": f"K {r['K_source']}, rot {r['rot_err_deg']:.2f} deg, ATE {100 * r['ate_rel']:.2f}%, "
                     f"{r['registered_sfm']}+{r['registered_after']} registered, {r['interpolated']} interpolated"}
           for r in rows]
    for r in real:
        for how in ("withheld", "given"):
            if how in r:
                w = r[how]
                out.append({"stage": "04_sfm", "backend": "sift", "case": f"{r['scene']} ({r['frames']} frames), K {how}",
                            "seconds": w["seconds_01_04"], "metric": "focal error %",
                            "value": round(100 * w["focal_rel_err"], 2),
                            "notes": f"K {w['K_source']}, rot {w['rot_err_deg']:.2f} deg, ATE {100 * w['ate_rel']:.2f}%, "
                                     f"{w['registered_sfm']}/{r['frames']} by SfM"})
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=list(CASES), help="scene:focal (x the width)")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--size", default="384x216")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "focal.json"))
    a = ap.parse_args()
    rows, real = [], []
    with tempfile.TemporaryDirectory(prefix="dshgs-focal-") as tmp:
        for case in a.cases:
            if ":" not in case:
                real.append(real_case(case, Path(tmp) / case))
                continue
            scene, focal = case.split(":")
            r = run_case(scene, float(focal), a.frames, a.size, Path(tmp))
            print(json.dumps(r), flush=True)
            rows.append(r)
    table = table_rows(rows, real)
    Path(a.out).write_text(json.dumps({"what": __doc__.splitlines()[0], "date": time.strftime("%Y-%m-%d %H:%M"),
                                       "cpus": os.cpu_count(), "cases": rows, "real": real, "table_rows": table}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
