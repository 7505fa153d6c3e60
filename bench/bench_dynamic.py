"""Stage 06 benchmark: hybrid 3D/4D Gaussians against plain 4DGS (all4d) on one scene.

Scene: `dshgs synth courtyard` (default 16 frames at 128x72, seed 0); stages 01-04 replaced
by ground truth (GT masks as 03's output, GT cameras and GT-depth points as 04's,
dshgs.synth.oracle), stage 05 run for real (dshgs.static.run.run, its cpu
defaults). Then stage 06 in three variants on the same inputs:
  hybrid        frozen static layer + 4D Gaussians, Eq. 7 alpha composite (default)
  hybrid-joint  the same, static and dynamic Gaussians in one depth-sorted rasterization
  all4d         plain 4DGS: no static model, every pixel dynamic, SfM-point init
each evaluated with `dshgs eval` (render PSNR vs frames, background PSNR vs the GT
background, foreground J = IoU of A_dyn > 0.5 with the GT masks), plus 4D Gaussian
counts, parameter bytes (4D and 3D) and training seconds; and hybrid-ho8 / all4d-ho8,
which hold every 8th frame out of stage 06's training (stage 05 holds out the same
frames), for the PSNR on frames neither layer was trained on. The issue's bar: render PSNR
>= 30 dB, background PSNR >= 28 dB, J >= 0.7 for the hybrid; the hybrid should use far
fewer 4D Gaussians (aim 5x) than all4d at equal or better PSNR.

    .venv/bin/python bench/bench_dynamic.py [--frames 16] [--size 128x72] [--iterations 1200]
                                            [--variants hybrid hybrid-joint all4d]

Writes bench/results/dynamic.json (with table_rows) and prints a markdown table. Seconds
on the shared 2-core machine are noisy; they never decide a test.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCH_TIMEOUT_S = 5400
VARIANTS = {"hybrid": {"mode": "hybrid", "composite": "alpha"},
            "hybrid-joint": {"mode": "hybrid", "composite": "joint"},
            "all4d": {"mode": "all4d", "composite": "alpha"},
            # every 8th frame held out of 06's training too (05 holds out the same frames)
            "hybrid-ho8": {"mode": "hybrid", "composite": "alpha", "holdout_every": 8},
            "all4d-ho8": {"mode": "all4d", "composite": "alpha", "holdout_every": 8}}


def _stage(name: str):
    s = importlib.util.spec_from_file_location(f"stage_{name}", ROOT / "stages" / name / "stage.py")
    m = importlib.util.module_from_spec(s)
    s.loader.exec_module(m)
    return m


def make_inputs(root: Path, frames: int, size: tuple[int, int], seed: int, log) -> dict:
    from dshgs.synth import generate
    from dshgs.synth.oracle import masks_from_scene, sfm_from_scene, source_from_scene
    from dshgs.stage import Context
    from dshgs.static.config import StaticConfig
    from dshgs.static.run import run as run_static

    scene = generate("courtyard", root / "scene", frames=frames, size=size, seed=seed, progress=False)
    src = source_from_scene(scene, root / "source")
    cls = masks_from_scene(scene, root / "03_classify")
    sfm = sfm_from_scene(scene, root / "04_sfm", n_points=4000, seed=seed)
    out05 = root / "05_static"
    out05.mkdir()
    t = time.perf_counter()
    ctx = Context(out=out05, inputs={"source": src, "03_classify": cls, "04_sfm": sfm}, params={}, log=log,
                  show_progress=False)
    counts = ctx.call(run_static, StaticConfig)
    log.info("05_static: %s in %.0f s", counts, time.perf_counter() - t)
    return {"scene": scene, "source": src, "03_classify": cls, "04_sfm": sfm, "05_static": out05,
            "static_seconds": time.perf_counter() - t, "static_counts": counts}


def run_variant(inputs: dict, out: Path, params: dict, log) -> dict:
    import torch

    from dshgs import io
    from dshgs.eval.score_export import evaluate
    from dshgs.stage import Context

    st = _stage("06_dynamic")
    p = dict(st.PARAMS)
    p.update(params)
    out.mkdir(parents=True)
    ctx = Context(out=out, inputs={k: inputs[k] for k in st.INPUTS if k in inputs}, params=p, log=log,
                  show_progress=False)
    t = time.perf_counter()
    counts = st.run(ctx)
    wall = time.perf_counter() - t
    m = io.read_json(out / "metrics.json")
    r = evaluate(out, inputs["scene"])
    ck = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=True)
    n_static = m["static_gaussians"]
    k_static = 3 + 3 + 4 + 1 + 3 * (int(ck["config"]["sh_degree"]) + 1) ** 2  # rough: floats per 3D Gaussian
    return {
        "params": params, "counts": counts, "stage_seconds": wall,
        "train_seconds": m["train_seconds"],
        "dynamic_gaussians": m["dynamic_gaussians"], "initial_gaussians": m["initial_gaussians"],
        "demoted_gaussians": m["demoted_gaussians"],
        "pruned_never_visible": m["pruned_never_visible"],
        "dynamic_parameter_bytes": m["parameter_bytes"],
        "static_gaussians": n_static,
        "render_psnr": r["render"]["psnr"], "render_ssim": r["render"]["ssim"],
        "background_psnr": r["background"]["psnr"],
        "background_psnr_static": r["background"]["psnr_static"],
        "foreground_J": r["foreground"]["J"], "foreground_F": r["foreground"]["F"],
        "psnr_dynamic_pixels": m["psnr_dynamic"], "psnr_static_pixels": m["psnr_static"],
        "train_frames": m.get("train"), "holdout_frames": m.get("holdout"),
        "gaussian_budget": m.get("gaussian_budget"),
        "static_parameter_bytes_est": int(n_static * k_static * 4),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--size", default="128x72")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iterations", type=int, default=1200)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "dynamic.json")
    ap.add_argument("--work", type=Path, default=None, help="keep the artifacts here")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    log = logging.getLogger("bench_dynamic")
    import torch

    torch.set_num_threads(1)
    w, h = (int(x) for x in args.size.lower().split("x"))
    work = args.work or Path(tempfile.mkdtemp(prefix="bench06-"))
    work.mkdir(parents=True, exist_ok=True)
    inputs = make_inputs(work / "inputs", args.frames, (w, h), args.seed, log)
    results = {}
    for name in args.variants:
        params = dict(VARIANTS[name], iterations=args.iterations)
        log.info("06_dynamic %s ...", name)
        results[name] = run_variant(inputs, work / name, params, log)
        log.info("%s: %s", name, json.dumps({k: v for k, v in results[name].items() if k != "params"}))
    case = f"synth courtyard {w}x{h}, {args.frames} frames"
    rows = []
    for name, r in results.items():
        for metric, key in (("psnr", "render_psnr"), ("background_psnr", "background_psnr"),
                            ("foreground_J", "foreground_J"), ("dynamic_gaussians", "dynamic_gaussians")):
            rows.append({"stage": "06_dynamic", "backend": name, "case": case,
                         "seconds": round(r["train_seconds"], 1), "metric": metric,
                         "value": None if r[key] is None else round(float(r[key]), 4),
                         "notes": f"{args.iterations} iterations, {r['dynamic_parameter_bytes']} B of 4D params",
                         "device": "cpu"})
    summary = {}
    if "hybrid" in results and "all4d" in results:
        hy, a4 = results["hybrid"], results["all4d"]
        summary = {"gaussian_ratio_all4d_over_hybrid": a4["dynamic_gaussians"] / max(hy["dynamic_gaussians"], 1),
                   "bytes_ratio_all4d_over_hybrid": a4["dynamic_parameter_bytes"] / max(hy["dynamic_parameter_bytes"], 1),
                   "psnr_hybrid_minus_all4d": hy["render_psnr"] - a4["render_psnr"],
                   "train_seconds_ratio_all4d_over_hybrid": a4["train_seconds"] / max(hy["train_seconds"], 1e-9)}
    if "hybrid-ho8" in results and "all4d-ho8" in results:
        h, a = results["hybrid-ho8"]["holdout_frames"], results["all4d-ho8"]["holdout_frames"]
        summary["holdout_psnr_hybrid"] = h["psnr"]
        summary["holdout_psnr_all4d"] = a["psnr"]
    hy = results.get("hybrid")
    bar = None
    if hy:
        bar = {"render_psnr>=30": hy["render_psnr"] >= 30.0,
               "background_psnr>=28": hy["background_psnr"] >= 28.0,
               "foreground_J>=0.7": (hy["foreground_J"] or 0) >= 0.7}
    doc = {"case": case, "iterations": args.iterations, "machine": platform.platform(),
           "static": {"seconds": inputs["static_seconds"], "counts": inputs["static_counts"]},
           "variants": results, "summary": summary, "issue_bar": bar, "table_rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2, default=float) + "\n")
    print(f"\n{case}, {args.iterations} iterations; stage 05: {inputs['static_counts']}\n")
    print("| variant | render PSNR (all / trained / held-out frames) | in masks | background PSNR "
          "| J (A_dyn>0.5) | 4D Gaussians | 4D bytes | demoted | train s |")
    print("|---|---|---|---|---|---|---|---|---|")
    fmt = lambda v, d=2: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
    for name, r in results.items():
        tr, ho = r["train_frames"] or {}, r["holdout_frames"] or {}
        print(f"| {name} | {fmt(r['render_psnr'])} / {fmt(tr.get('psnr'))} / {fmt(ho.get('psnr'))} "
              f"| {fmt(r['psnr_dynamic_pixels'])} | {fmt(r['background_psnr'])} | {fmt(r['foreground_J'], 3)} "
              f"| {r['dynamic_gaussians']} | {r['dynamic_parameter_bytes']} | {r['demoted_gaussians']} "
              f"| {r['train_seconds']:.0f} |")
    if summary:
        print(f"\nall4d / hybrid: {summary['gaussian_ratio_all4d_over_hybrid']:.2f}x Gaussians, "
              f"{summary['bytes_ratio_all4d_over_hybrid']:.2f}x bytes; PSNR hybrid - all4d = "
              f"{summary['psnr_hybrid_minus_all4d']:+.2f} dB")
    print(f"issue bar (hybrid): {bar}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
