"""Time `dshgs.synth.generate` and report how rich its frames are for matching.

Per scene: wall and process-CPU seconds for the whole generate() (render + PNG/NPY
writes), seconds per frame, and the machine's 1-minute load average at the start
(this machine's 2 cores are shared, so wall time depends on the others' work).
For courtyard also: SIFT keypoints per frame and ratio-test matches / fundamental-matrix
inliers between frame 0 and frames 1, 5, 10 (how much SfM has to work with).
Writes bench/results/synth_speed.json.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from dshgs.synth import SCENES, generate

ROOT = Path(__file__).resolve().parents[1]


def match_stats(scene: Path, pairs=(1, 5, 10)) -> dict:
    sift = cv2.SIFT_create()

    def features(i):
        return sift.detectAndCompute(cv2.imread(str(scene / "frames" / f"{i:05d}.png"), 0), None)

    k0, d0 = features(0)
    out = {"keypoints_frame0": len(k0), "pairs": {}}
    for j in pairs:
        k1, d1 = features(j)
        knn = cv2.BFMatcher().knnMatch(d0, d1, k=2)
        good = [m for m, n in knn if m.distance < 0.75 * n.distance]
        inliers = 0
        if len(good) >= 8:
            p0 = np.float32([k0[m.queryIdx].pt for m in good])
            p1 = np.float32([k1[m.trainIdx].pt for m in good])
            _, mask = cv2.findFundamentalMat(p0, p1, cv2.FM_RANSAC, 1.0, 0.999)
            inliers = int(mask.sum()) if mask is not None else 0
        out["pairs"][f"0-{j}"] = {"matches": len(good), "inliers": inliers}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--size", default="256x144", help="WxH")
    ap.add_argument("--scenes", nargs="*", default=list(SCENES))
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "synth_speed.json")
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    results = {"frames": args.frames, "size": [w, h], "scenes": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scenes:
            load = os.getloadavg()[0]
            t0, c0 = time.perf_counter(), time.process_time()
            scene = generate(name, Path(tmp) / name, frames=args.frames, size=(w, h),
                             progress=False)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            row = {"wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
                   "cpu_s_per_frame": round(cpu / args.frames, 3),
                   "load_avg_1min_at_start": round(load, 1)}
            if name == "courtyard" and args.frames > 10:
                row["sift"] = match_stats(scene)
            results["scenes"][name] = row
            print(name, json.dumps(row))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    print("wrote", args.out)


if __name__ == "__main__":
    main()
