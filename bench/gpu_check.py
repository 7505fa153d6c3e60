"""The GPU check of issue 20, in one command (bench/gpu_check.sh runs it): on a CUDA
machine from a fresh checkout, in under 8 minutes,

1. raster: gsplat against our CPU kernel on the same scenes (3 sizes, trained-like and
   random), forward image/alpha and every gradient, relative L2 errors against float32
   tolerances (those of tests/raster/test_raster_gsplat.py: 1e-4 image/alpha, 2e-3 gradients);
2. speed of 05_static and 06_dynamic at 1920x1080 on CUDA: `dshgs synth courtyard`
   (--frames, default 8) with GT cameras and GT-depth points (no 01-04: they are CPU
   stages), a fixed number of steps each, ms per step (05's split by part) and wall.

    bash bench/gpu_check.sh [--frames 8] [--steps05 300] [--steps06 200] [--size 1920x1080]

Without CUDA it runs the CPU-side parts only (the CPU kernel on the raster scenes, and
05/06 on the CPU at --cpu-size, default 160x90, a handful of steps) so that the script
itself is known to work, writes the JSON with "cuda": false and exits 2. Results go to
bench/results/gpu_check.json after every part (a timeout keeps what finished).
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import platform
import sys
import tempfile
import time
import traceback
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("GOMP_SPINCOUNT", "10000")  # a short spin, then sleep (dshgs/runtime.py)
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "lib"))
OUT = ROOT / "bench" / "results" / "gpu_check.json"
TOL = {"image": 1e-4, "alpha": 1e-4}
GRAD_TOL = 2e-3
NAMES = ["image", "alpha", "means", "quats", "scales", "opacities", "sh"]


def raster_scene(N: int, W: int, H: int, seed: int):
    """Gaussians in front of an identity camera, inside the rules both backends share
    (opacity < 0.99, boxes inside the image: see tests/raster/test_raster_gsplat.py)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    f = 0.9 * W
    z = 3.0 + torch.rand(N, generator=g)
    u = (torch.rand(N, generator=g) - 0.5) * 0.7 * W
    v = (torch.rand(N, generator=g) - 0.5) * 0.7 * H
    means = torch.stack([u * z / f, v * z / f, z], -1)
    spacing = (0.7 * W * 0.7 * H / N) ** 0.5 * 3.5 / f     # about one pixel-spacing apart
    scales = spacing * torch.exp(torch.randn(N, 3, generator=g) * 0.3)
    quats = torch.randn(N, 4, generator=g)
    opac = torch.sigmoid(torch.randn(N, generator=g) + 1.0).clamp(max=0.95)
    sh = torch.randn(N, 16, 3, generator=g) * 0.2
    K = torch.tensor([[[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]]])
    return (means, quats, scales, opac, sh), torch.eye(4)[None], K


def run_raster(backend: str, dev: str, leaves, vm, K, W, H):
    import torch

    from dshgs.raster import rasterize

    ls = [t.to(dev).requires_grad_() for t in leaves]
    out, alpha, _ = rasterize(*ls, vm.to(dev), K.to(dev), W, H, sh_degree=3, backend=backend,
                              render_mode="RGB+ED")
    (out[..., :3].square().sum() + alpha.sum()).backward()
    if dev == "cuda":
        torch.cuda.synchronize()
    return [out[..., :3].detach().cpu(), alpha.detach().cpu()] + [x.grad.cpu() for x in ls]


def part_raster(cuda: bool) -> list[dict]:
    rows = []
    for N, W, H, seed in ((300, 64, 48, 1), (5000, 256, 192, 2), (50000, 960, 540, 3)):
        leaves, vm, K = raster_scene(N, W, H, seed)
        t = time.perf_counter()
        cpu = run_raster("cpu", "cpu", leaves, vm, K, W, H)
        row = {"case": f"{N} Gaussians {W}x{H}", "cpu_seconds": round(time.perf_counter() - t, 3),
               "cpu_image_mean": round(float(cpu[0].mean()), 6)}
        if cuda:
            run_raster("gsplat", "cuda", leaves, vm, K, W, H)            # warm-up / JIT
            t = time.perf_counter()
            gs = run_raster("gsplat", "cuda", leaves, vm, K, W, H)
            row["gsplat_seconds"] = round(time.perf_counter() - t, 4)
            errs = {n: float((a - b).norm() / b.norm().clamp_min(1e-12)) for n, a, b in zip(NAMES, cpu, gs)}
            row["rel_err"] = {n: round(e, 8) for n, e in errs.items()}
            row["agree"] = all(e < TOL.get(n, GRAD_TOL) for n, e in errs.items())
        rows.append(row)
        print("raster", row, flush=True)
    return rows


def part_stages(dev: str, size: tuple[int, int], frames: int, steps05: int, steps06: int, log) -> dict:
    import importlib.util

    import torch

    from dshgs import io
    from dshgs.synth import generate
    from dshgs.dynamic.run import run as run_dynamic
    from dshgs.synth.oracle import masks_from_scene, sfm_from_scene, source_from_scene
    from dshgs.dynamic.config import DynamicConfig
    from dshgs.stage import Context
    from dshgs.static.config import StaticConfig
    from dshgs.static.run import run as run_static

    def params(name):
        s = importlib.util.spec_from_file_location(f"s{name}", ROOT / "stages" / name / "stage.py")
        m = importlib.util.module_from_spec(s)
        s.loader.exec_module(m)
        return dict(m.PARAMS)

    res = {"size": f"{size[0]}x{size[1]}", "frames": frames, "device": dev}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t = time.perf_counter()
        scene = generate("courtyard", root / "scene", frames=frames, size=size, seed=0, progress=False)
        src = source_from_scene(scene, root / "source")
        cls = masks_from_scene(scene, root / "03_classify")
        sfm = sfm_from_scene(scene, root / "04_sfm", n_points=50000 if dev == "cuda" else 3000, seed=0)
        res["prep_seconds"] = round(time.perf_counter() - t, 1)
        p05 = params("05_static")
        p05.update(iterations=steps05, densify_start=min(100, steps05 // 3), densify_every=50,
                   eval_every=0, checkpoint_every=0)
        out05 = root / "05_static"
        t = time.perf_counter()
        inputs = {"source": src, "03_classify": cls, "04_sfm": sfm}
        c05 = Context(out05, inputs, p05, device=dev, log=log, show_progress=False).call(run_static, StaticConfig)
        if dev == "cuda":
            torch.cuda.synchronize()
        m05 = io.read_json(out05 / "metrics.json")
        res["05_static"] = {"steps": steps05, "stage_seconds": round(time.perf_counter() - t, 1),
                            "train_seconds": m05["train_wall_seconds"], "ms_per_step": m05["ms_per_step"],
                            "gaussians": c05["static_gaussians"], "train_psnr": c05["train_psnr"]}
        print("05_static", res["05_static"], flush=True)
        p06 = params("06_dynamic")
        p06.update(iterations=steps06, checkpoint_every=0) if "checkpoint_every" in p06 else p06.update(iterations=steps06)
        out06 = root / "06_dynamic"
        t = time.perf_counter()
        c06 = Context(out06, {**inputs, "05_static": out05}, p06, device=dev, log=log,
                      show_progress=False).call(run_dynamic, DynamicConfig)
        if dev == "cuda":
            torch.cuda.synchronize()
        m06 = io.read_json(out06 / "metrics.json")
        res["06_dynamic"] = {"steps": steps06, "stage_seconds": round(time.perf_counter() - t, 1),
                             "train_seconds": m06.get("train_seconds"),
                             "ms_per_step": round(1e3 * m06["train_seconds"] / max(steps06, 1), 1)
                             if m06.get("train_seconds") else None,
                             "dynamic_gaussians": c06.get("dynamic_gaussians")}
        print("06_dynamic", res["06_dynamic"], flush=True)
        if dev == "cuda":
            res["cuda_peak_mb"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    return res


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--steps05", type=int, default=300)
    ap.add_argument("--steps06", type=int, default=200)
    ap.add_argument("--cpu-size", default="160x90", help="05/06 size of the CPU-only run")
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    log = logging.getLogger("gpu_check")
    import torch

    cuda = torch.cuda.is_available()
    blob = {"date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "machine": {"host": platform.node(), "cpus": os.cpu_count(), "torch": torch.__version__,
                        "gpu": torch.cuda.get_device_name(0) if cuda else None},
            "cuda": cuda, "parts": {}, "errors": {}}
    try:
        import gsplat
        blob["machine"]["gsplat"] = gsplat.__version__
    except ImportError as e:
        blob["machine"]["gsplat"] = None
        if cuda:
            print(f"gsplat does not import ({e}): pip install gsplat (pyproject extra 'gpu')", file=sys.stderr)
            cuda = False

    def save():
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(blob, indent=2) + "\n")

    for name, fn in (("raster", lambda: part_raster(cuda)),
                     ("stages", lambda: part_stages("cuda" if cuda else "cpu",
                                                    tuple(int(v) for v in (a.size if cuda else a.cpu_size).split("x")),
                                                    a.frames if cuda else 4,
                                                    a.steps05 if cuda else 20, a.steps06 if cuda else 10, log))):
        t = time.perf_counter()
        try:
            blob["parts"][name] = fn()
        except Exception as e:  # a failed part is recorded and the next one runs
            blob["errors"][name] = f"{type(e).__name__}: {e}\n{traceback.format_exc()[-1500:]}"
            print(f"{name} failed: {e}", file=sys.stderr)
        blob.setdefault("part_seconds", {})[name] = round(time.perf_counter() - t, 1)
        save()
    agree = all(r.get("agree", False) for r in blob["parts"].get("raster", [])) if cuda else None
    blob["raster_agree"] = agree
    save()
    print(f"wrote {a.out}")
    if not cuda:
        print("gpu_check: no CUDA (or no gsplat) here: only the CPU-side parts ran; the gsplat "
              "comparison and the 1920x1080 CUDA timings have NOT run", file=sys.stderr)
        return 2
    if blob["errors"] or not agree:
        print(f"gpu_check: FAILED (errors: {list(blob['errors'])}, raster agree: {agree})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
