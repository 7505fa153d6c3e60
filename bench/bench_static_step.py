"""Stage 05's training step split by part: ms per step of the rasterizer's forward and
backward, the loss (masked L1 + D-SSIM, forward and backward), the optimisers and the
densification bookkeeping, at 480x270 with ~100k Gaussians on 2 threads (issue 20).

    .venv/bin/python bench/bench_static_step.py [--steps 60] [--threads 2] [--gaussians 100000]
                                                [--tag after]

The scene is `dshgs synth courtyard` at 480x270 (10 frames), with its GT cameras and
`--gaussians` points back-projected from the GT depth (so the model starts at that size;
max_gaussians is the same, so it stays there), densification every 20 steps from step 10.
The first 3 steps (allocator and cache warm-up) are not counted. Results are kept per
--tag in bench/results/static_step.json (so "before" and "after" sit side by side).
Timings are of a shared 2-core machine: noisy.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
import tempfile
import time
from pathlib import Path

# as the CLI does: OpenMP threads sleep at barriers instead of spinning (a shared machine)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("GOMP_SPINCOUNT", "10000")  # a short spin, then sleep (dshgs/runtime.py)
ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "results" / "static_step.json"
WARMUP = 3


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--gaussians", type=int, default=100000)
    ap.add_argument("--tag", default="current")
    ap.add_argument("--hang-dump", type=float, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.hang_dump:
        import faulthandler
        faulthandler.dump_traceback_later(a.hang_dump, exit=True)
    sys.path.insert(0, str(ROOT / "lib"))
    import torch

    torch.set_num_threads(a.threads)
    from dshgs.synth import generate
    from dshgs.train.cameras import load_cameras, read_normalization
    from dshgs.artifacts import read_points
    from dshgs.train.inputs import load_frames, static_weights
    from dshgs.synth.oracle import sfm_from_scene
    from dshgs.static.config import StaticConfig
    from dshgs.static.train import StepTimer, TrainData, train_static
    import dshgs.static.train as static

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene = generate("courtyard", tmp / "scene", frames=10, size=(480, 270), seed=0)
        sfm = sfm_from_scene(scene, tmp / "sfm", n_points=a.gaussians, seed=0)
        norm = read_normalization(sfm / "normalization.json")
        cams = load_cameras(sfm / "cameras.json", norm, 10)
        frames = sorted((scene / "frames").glob("*.png"))
        images = load_frames(frames, cams.frame_ids, 480, 270)
        weights, _ = static_weights(scene / "masks", cams.frame_ids, (480, 270), 480, 270, 2)
        data = TrainData(images, weights, cams, list(range(10)), [])
        xyz, rgb = read_points(sfm / "sparse")
        cfg = StaticConfig(iterations=a.steps + WARMUP, densify_start=10, densify_every=20,
                          max_gaussians=a.gaussians, eval_every=0)

        # count from step WARMUP on: a timer whose first WARMUP steps are dropped
        class Timer(StepTimer):
            def start(self):
                if self.steps == WARMUP and not getattr(self, "warm", False):
                    self.total = dict.fromkeys(self.PARTS, 0.0)
                    self.cpu = dict.fromkeys(self.PARTS, 0.0)
                    self.steps = 0
                    self.warm = True
                super().start()
        static.StepTimer = Timer
        t0 = time.perf_counter()
        res = train_static(data, norm.apply(xyz), rgb, cfg)
    ms = res.ms_per_step
    print(f"training wall {time.perf_counter() - t0:.1f} s")
    print(json.dumps(ms))
    blob = json.loads(OUT.read_text()) if OUT.is_file() else {}
    blob.setdefault("runs", {})[a.tag] = {
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "load_avg": round(os.getloadavg()[0], 1), "threads": a.threads, "size": "480x270",
        "gaussians_start": int(len(xyz)), "gaussians_end": len(res.model), "steps": ms["steps"],
        "ms_per_step": ms}
    blob["table_rows"] = [
        {"stage": "05_static", "backend": f"step ({tag})", "case": f"courtyard 480x270, {r['gaussians_start']} Gaussians",
         "seconds": r["ms_per_step"]["total"] / 1e3, "metric": "non_raster_share",
         "value": r["ms_per_step"]["non_raster_share"],
         "notes": "wall " + ", ".join(f"{k} {r['ms_per_step'][k]} ms" for k in StepTimer.PARTS)
                  + "; cpu " + ", ".join(f"{k} {r['ms_per_step']['cpu_ms'][k]} ms" for k in StepTimer.PARTS)
                  + f"; {r['threads']} threads, load {r['load_avg']}"}
        for tag, r in blob["runs"].items()]
    OUT.write_text(json.dumps(blob, indent=2) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
