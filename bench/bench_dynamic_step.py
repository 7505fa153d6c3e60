"""Stage 06's training step against the size of the 4D model (issue 20: "linear in frames").

A long clip's dynamic layer holds more 4D Gaussians (initial samples per frame, up to
max_gaussians), but one frame renders only those whose marginal p(t) passes the cull, about
the same number whatever the clip's length. What grows with the model is the part of a step
that touches every Gaussian: the cull (each Gaussian's temporal variance, from its 4D
rotation), the dense gradients of the gathered rows and Adam. This measures ms per step split
into cull / raster (slice, rasterize, loss, backward) / optimizer for N 4D Gaussians spread
evenly over F frames (temporal std one frame interval, so a frame renders ~N/F x 2.5 of
them), at 480x270 on one thread (06's default `threads`), with the cull's temporal variance
computed two ways in PyTorch: `full_R` (the whole 4x4 rotation, as before) and `time_row`
(its time row alone, slicing.time_variance), both with the PyTorch slice
(slice_cpp.ENABLED off); and `fused`, today's CPU path: the compiled cull and slice
(gaussians4d/slice_cpp.py, bench/bench_slice4d.py for the slice alone). All give the same
numbers to float32 rounding (tests/gaussians4d/test_slicing.py, test_slice_cpp.py); only the
time differs.

    .venv/bin/python bench/bench_dynamic_step.py [--sizes 20000:100 40000:200 80000:400]
        [--steps 30]

Results: bench/results/dynamic_step.json (table_rows). The fitted exponent of ms per step
against N says how far the per-step cost is from flat. Timings are of a shared 2-core
machine: noisy.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "results" / "dynamic_step.json"
sys.path.insert(0, str(ROOT / "lib"))

import torch  # noqa: E402

from dshgs.gaussians4d import slice_cpp, slicing  # noqa: E402
from dshgs.gaussians4d.model import PARAM_NAMES, Gaussians4D  # noqa: E402
from dshgs.gaussians4d.render import render_dynamic  # noqa: E402

W, H = 480, 270
VARIANTS = ("full_R", "time_row", "fused")
K = torch.tensor([[400.0, 0, W / 2], [0, 400.0, H / 2], [0, 0, 1]])


def full_r_time_variance(log_scales, q_left, q_right):
    """The previous Sigma_tt: the whole L = R S [N,4,4], then its time row."""
    L = slicing.scale_rotation_4d(log_scales, q_left, q_right)
    return (L[..., 3, :] ** 2).sum(-1)


def measure(n: int, frames: int, steps: int, variant: str) -> dict:
    gen = torch.Generator().manual_seed(0)
    xyz = torch.randn(n, 3, generator=gen) * 0.3 + torch.tensor([0.0, 0.0, 3.0])
    model = Gaussians4D.from_points(xyz, torch.rand(n, generator=gen), torch.rand(n, 3, generator=gen),
                                    0.01, 1.0 / (frames - 1), sh_degree=1, time_degree=1)
    model.requires_grad_(True)
    opt = torch.optim.Adam([{"params": [model.params[k]], "lr": 1e-4} for k in PARAM_NAMES],
                           eps=1e-15, fused=True)
    keep = slicing.time_variance
    if variant == "full_R":
        slicing.time_variance = full_r_time_variance
    slice_cpp.ENABLED = variant == "fused"
    parts = {"cull": 0.0, "raster": 0.0, "optimizer": 0.0}
    visible = []
    try:
        for s in range(steps + 3):
            t = float(torch.rand(1, generator=gen))
            t0 = time.perf_counter()
            with torch.no_grad():  # the cull alone, as at_time does it first
                p = model.params
                if variant == "fused":
                    slice_cpp.cull_index(p["times"], p["log_scales"], p["q_left"], p["q_right"], t,
                                         slicing.MIN_TIME_STD, slicing.CULL_THRESHOLD)
                else:
                    var = slicing.time_variance(p["log_scales"], p["q_left"], p["q_right"])
                    torch.nonzero(slicing.marginal(t, p["times"], var) >= slicing.CULL_THRESHOLD)
            t1 = time.perf_counter()
            r = render_dynamic(model, t, torch.eye(4), K, W, H, "cpu")
            (r["color"].mean() + r["alpha"].mean()).backward()
            t2 = time.perf_counter()
            opt.step()
            opt.zero_grad(set_to_none=True)
            t3 = time.perf_counter()
            if s >= 3:  # allocator and cache warm-up
                parts["cull"] += t1 - t0
                parts["raster"] += (t2 - t1) - (t1 - t0)  # render_dynamic culls once more
                parts["optimizer"] += t3 - t2
                visible.append(r["index"].numel())
    finally:
        slicing.time_variance = keep
        slice_cpp.ENABLED = True
    ms = {k: round(1000 * v / steps, 2) for k, v in parts.items()}
    # a training step culls once (inside render_dynamic); the timed cull above is a copy of it
    ms["total"] = round(ms["cull"] + ms["raster"] + ms["optimizer"], 2)
    return {"gaussians": n, "frames": frames, "variant": variant, "ms_per_step": ms,
            "visible_median": sorted(visible)[len(visible) // 2]}


def exponent(xs, ys) -> float:
    lx = [math.log(x) for x in xs]
    ly = [math.log(y) for y in ys]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly)) / sum((a - mx) ** 2 for a in lx)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["20000:100", "40000:200", "80000:400"],
                    help="N:F, 4D Gaussians over frames")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    runs = []
    for variant in VARIANTS:
        for nf in a.sizes:
            n, f = (int(v) for v in nf.split(":"))
            runs.append(measure(n, f, a.steps, variant))
            print(json.dumps(runs[-1]), flush=True)
    fits = {}
    for variant in VARIANTS:
        rs = [r for r in runs if r["variant"] == variant]
        fits[variant] = round(exponent([r["gaussians"] for r in rs], [r["ms_per_step"]["total"] for r in rs]), 3)
    rows = [{"stage": "06_dynamic", "backend": f"step ({r['variant']})",
             "case": f"{r['gaussians']} 4D Gaussians over {r['frames']} frames, 480x270",
             "seconds": r["ms_per_step"]["total"] / 1000, "metric": "ms_per_step_cull",
             "value": r["ms_per_step"]["cull"],
             "notes": f"cull {r['ms_per_step']['cull']} ms, raster {r['ms_per_step']['raster']} ms, "
                      f"optimizer {r['ms_per_step']['optimizer']} ms; ~{r['visible_median']} rendered; "
                      f"{a.threads} thread(s)", "device": "cpu"} for r in runs]
    blob = {"what": __doc__.splitlines()[0], "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "machine": f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f} at the end (shared)",
            "threads": a.threads, "steps": a.steps, "runs": runs,
            "exponent_ms_per_step_vs_gaussians": fits, "table_rows": rows}
    OUT.write_text(json.dumps(blob, indent=1))
    print(json.dumps(fits))


if __name__ == "__main__":
    main()
