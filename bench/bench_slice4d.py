"""Stage 06's slice of 4D Gaussians on the CPU: the fused C++ op against the PyTorch reference.

Three timings, each old (slice_cpp.ENABLED = False: slicing.slice_at_torch, the PyTorch cull
and the per-parameter gathers) against new (the compiled op), run back to back and
interleaved, min over repeats (the machine is shared; the min is the least disturbed run):
  - slice_at + backward alone on M visible Gaussians;
  - Gaussians4D.at_time + backward on a model of N 4D Gaussians (~M visible at t);
  - a whole render_dynamic training step (at_time, rasterize 480x270, backward, fused Adam).
One thread (06's default).

    .venv/bin/python bench/bench_slice4d.py [--n 59000] [--frames 56] [--repeats 9]

Results: bench/results/slice4d.json.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "results" / "slice4d.json"
sys.path.insert(0, str(ROOT / "lib"))

import torch  # noqa: E402

from dshgs import runtime  # noqa: E402

from dshgs.gaussians4d import slice_cpp, slicing  # noqa: E402
from dshgs.gaussians4d.model import PARAM_NAMES, Gaussians4D, means4d  # noqa: E402
from dshgs.gaussians4d.render import render_dynamic  # noqa: E402

W, H = 480, 270
K = torch.tensor([[400.0, 0, W / 2], [0, 400.0, H / 2], [0, 0, 1]])


def make_model(n: int, frames: int) -> Gaussians4D:
    """n 4D Gaussians spread over `frames` frames (time std one frame interval), moving and
    tilted so every term of the slice is live."""
    g = torch.Generator().manual_seed(0)
    xyz = torch.randn(n, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 3.0])
    m = Gaussians4D.from_points(xyz, torch.rand(n, generator=g), torch.rand(n, 3, generator=g),
                                0.01, 1.0 / (frames - 1), sh_degree=1, time_degree=1,
                                velocity=torch.randn(n, 3, generator=g) * 0.2)
    m.params["q_left"] += 0.02 * torch.randn(n, 4, generator=g)
    return m.requires_grad_(True)


def timed(fn, enabled: bool) -> float:
    slice_cpp.ENABLED = enabled
    try:
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0
    finally:
        slice_cpp.ENABLED = True


def compare(name: str, fn, repeats: int) -> dict:
    for flag in (False, True):  # warm-up (allocator, first-call costs)
        timed(fn, flag)
    old, new = [], []
    for _ in range(repeats):
        old.append(timed(fn, False))
        new.append(timed(fn, True))
    r = {"case": name, "old_ms_min": round(1000 * min(old), 2), "new_ms_min": round(1000 * min(new), 2),
         "old_ms_median": round(1000 * sorted(old)[len(old) // 2], 2),
         "new_ms_median": round(1000 * sorted(new)[len(new) // 2], 2)}
    r["speedup_min"] = round(r["old_ms_min"] / r["new_ms_min"], 2)
    print(json.dumps(r), flush=True)
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=59000)
    ap.add_argument("--frames", type=int, default=56)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--t", type=float, default=0.5)
    a = ap.parse_args()
    torch.set_num_threads(1)
    runtime.keep_freed_memory()  # as both trainers do: full-size fills reuse warm pages
    model = make_model(a.n, a.frames)
    t = a.t
    visible = int(model.at_time(t)["index"].numel())
    p = model.params

    # slice_at alone on the visible rows (gathered once, outside the timing)
    idx = model.at_time(t)["index"]
    rows = [x.detach()[idx].clone().requires_grad_(True)
            for x in (means4d(p), p["log_scales"], p["q_left"], p["q_right"])]
    gen = torch.Generator().manual_seed(1)
    ups = (torch.randn(visible, 3, generator=gen), torch.randn(visible, 3, 3, generator=gen),
           torch.randn(visible, generator=gen))

    def slice_step():
        out = slicing.slice_at(*rows, t)
        torch.autograd.backward(out, ups)
        for x in rows:
            x.grad = None

    def at_time_step():
        s = model.at_time(t)
        (s["means"].sum() + s["covars"].sum() + s["opacities"].sum() + s["sh"].sum()).backward()
        for k in PARAM_NAMES:
            p[k].grad = None

    opt = torch.optim.Adam([{"params": [p[k]], "lr": 1e-6} for k in PARAM_NAMES], eps=1e-15,
                           fused=True)

    def render_step():
        r = render_dynamic(model, t, torch.eye(4), K, W, H, "cpu")
        (r["color"].mean() + r["alpha"].mean()).backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    runs = [compare(f"slice_at + backward, M={visible}", slice_step, a.repeats),
            compare(f"at_time + backward, N={a.n}, M={visible}", at_time_step, a.repeats),
            compare(f"render_dynamic step (at_time, raster {W}x{H}, backward, Adam), N={a.n}, "
                    f"M={visible}", render_step, a.repeats)]
    blob = {"what": __doc__.splitlines()[0],
            "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "machine": f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f} at the end",
            "notes": "one thread, pinned with taskset to a core shared with other work "
                     "(~5-8x slower than a quiet core, noisy): old and new run interleaved, "
                     "compare the two, not against other files' absolute numbers",
            "threads": 1, "repeats": a.repeats, "n": a.n, "frames": a.frames, "visible": visible,
            "runs": runs,
            "table_rows": [{"stage": "06_dynamic", "backend": f"cpu {label}", "case": r["case"],
                            "seconds": ms / 1000, "metric": "speedup_min", "value": r["speedup_min"],
                            "notes": f"seconds: median of {a.repeats}; speed-up of the mins "
                                     f"(old {r['old_ms_min']} ms, new {r['new_ms_min']} ms), "
                                     f"interleaved; 1 thread on a shared core",
                            "device": "cpu"}
                           for r in runs for label, ms in (("slice torch", r["old_ms_median"]),
                                                           ("slice fused", r["new_ms_median"]))]}
    OUT.write_text(json.dumps(blob, indent=1))


if __name__ == "__main__":
    main()
