"""Forward+backward time of the cpu rasteriser (compiled kernel and PyTorch fallback) and
of the dense float64 reference, N in {10k, 100k} at 128x128 and 256x256.

Scene: N points uniform in the view frustum (depth 2..6), scales = the mean spacing of
the points (what a 3DGS init from a point cloud of that density gives), random
rotations, opacities sigmoid(N(0,1)), one camera. Writes bench/results/raster.json with
wall and process-CPU milliseconds (min over repeats), the intersections count and the
mean number of Gaussians composited per pixel (depth complexity), so numbers from
differently loaded machines can be compared. The reference is only run where feasible.

    .venv/bin/python bench/bench_raster.py [--threads 2] [--repeats 5] [--quick]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def scene(N: int, W: int, H: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    z = 2 + 4 * torch.rand(N, generator=g)
    x = (torch.rand(N, generator=g) - 0.5) * z * 1.2
    y = (torch.rand(N, generator=g) - 0.5) * z * 1.2 * H / W
    means = torch.stack([x, y, z], -1)
    volume = (6.0 ** 3 - 2.0 ** 3) / 3 * 1.2 * 1.2 * H / W
    spacing = (volume / N) ** (1 / 3) * 0.55  # mean nearest-neighbour distance
    scales = spacing * torch.exp(0.3 * torch.randn(N, 3, generator=g))
    quats = torch.randn(N, 4, generator=g)
    opac = torch.sigmoid(torch.randn(N, generator=g))
    colors = torch.rand(N, 3, generator=g)
    K = torch.tensor([[W / 1.2, 0, W / 2], [0, W / 1.2, H / 2], [0, 0, 1]])
    return [means, quats, scales, opac, colors], torch.eye(4)[None], K[None]


def time_ours(leaves, vm, K, W, H, repeats):
    from dshgs.raster import rasterize

    best_wall = best_cpu = float("inf")
    info = {}
    for _ in range(repeats):
        for t in leaves:
            t.grad = None
        t0, c0 = time.perf_counter(), time.process_time()
        out, alpha, meta = rasterize(*leaves, vm, K, W, H, backend="cpu")
        (out.sum() + alpha.sum()).backward()
        best_wall = min(best_wall, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
        info = {"backend": meta["backend"], "mean_alpha": float(alpha.detach().mean())}
    return best_wall * 1e3, best_cpu * 1e3, info


def time_reference(leaves, vm, K, W, H):
    from raster_reference import render_reference

    ref = [t.detach().double().requires_grad_() for t in leaves]
    t0, c0 = time.perf_counter(), time.process_time()
    img, acc, _ = render_reference(*ref, vm[0].double(), K[0].double(), W, H)
    (img.sum() + acc.sum()).backward()
    return (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3


def main() -> Path:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="10k at 128x128 only")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "raster.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from dshgs.raster import cpu_ext
    from dshgs.raster.composite_torch import bin_gaussians
    from dshgs.raster.projection import covariance_from_quat_scale, project

    cpu_ext.load()  # compile outside the timings
    cases = [(1_000, 128), (10_000, 128)] if args.quick else \
        [(1_000, 128), (10_000, 128), (10_000, 256), (100_000, 128), (100_000, 256)]
    rows = []
    for N, S in cases:
        leaves, vm, K = scene(N, S, S)
        with torch.no_grad():
            p = project(leaves[0], covariance_from_quat_scale(leaves[1], leaves[2]), leaves[3], vm, K, S, S)
            ids, _, _ = bin_gaussians(p.means2d, p.radii, p.depths, S, S)
        row = {"N": N, "width": S, "height": S, "intersections": int(ids.numel()),
               "mean_radius_px": float(p.radii[p.valid].float().mean())}
        leaves = [t.requires_grad_() for t in leaves]
        for impl in ("cpp", "torch"):
            if impl == "torch" and N * S * S > 10_000 * 128 * 128 and not os.environ.get("BENCH_ALL"):
                continue  # the fallback is minutes here; BENCH_ALL=1 to run it anyway
            os.environ["DSHGS_RASTER"] = impl
            reps = args.repeats if impl == "cpp" else 1
            wall, cpu, info = time_ours(leaves, vm, K, S, S, reps)
            row[impl] = {"fwd_bwd_ms": round(wall, 2), "cpu_ms": round(cpu, 2), **info}
            print(f"N={N:>6} {S}x{S} {info['backend']:>9}: {wall:8.1f} ms wall, {cpu:8.1f} ms cpu",
                  flush=True)
        os.environ.pop("DSHGS_RASTER", None)
        if N * S * S <= 1_000 * 128 * 128:  # dense reference: O(N * pixels) memory
            wall, cpu = time_reference(leaves, vm, K, S, S)
            row["dense_reference_f64"] = {"fwd_bwd_ms": round(wall, 1), "cpu_ms": round(cpu, 1)}
            print(f"N={N:>6} {S}x{S} dense f64: {wall:8.1f} ms wall", flush=True)
        rows.append(row)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"threads": args.threads, "repeats": args.repeats, "machine": platform.machine(),
            "cpus": os.cpu_count(), "load_avg": os.getloadavg(), "torch": torch.__version__,
            "when": time.strftime("%Y-%m-%d %H:%M:%S")}
    out.write_text(json.dumps({"meta": meta, "results": rows}, indent=2))
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
