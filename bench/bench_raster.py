"""Forward+backward time of the cpu rasteriser (compiled kernel and PyTorch fallback) and
of the dense float64 reference, N in {10k, 100k} at 128x128 and 256x256.

Scenes, one camera:
- "init": N points uniform in the view frustum (depth 2..6), scales = the mean spacing
  of the points (what a 3DGS init from a point cloud of that density gives), random
  rotations, opacities sigmoid(N(0,1)): heavy, ~160 Gaussians per pixel before it
  saturates.
- "trained": what a trained model looks like to the rasteriser: N flat Gaussians on a
  bumpy surface at depth ~4 (30% pushed up to 0.6 behind it), scales half the spacing,
  opacities sigmoid(N(1.5,1)): few Gaussians overlap per pixel (alpha ~0.86).
Writes bench/results/raster.json: wall and process-CPU milliseconds per repeat (the
machine is shared, so the CPU time is the number to compare), on 1 and on --threads
threads, kernel-only times (compositing forward/backward, thread CPU, 1 thread), the
intersections count and the mean 1 + list position of the last contributing Gaussian
per pixel (depth complexity), plus a "table_rows" list (bench/README.md). The PyTorch
fallback and the dense float64 reference run only where feasible.

OMP_WAIT_POLICY defaults to PASSIVE here (set before torch loads OpenMP): on a shared,
oversubscribed machine OpenMP's default spin-waiting at every barrier burns several
times the useful CPU time once a thread is descheduled (measured: 10k at 128x128 on
2 threads, 129 ms process CPU spinning vs 26 ms passive). Export OMP_WAIT_POLICY to
measure another policy; meta.omp_wait_policy records it.

    .venv/bin/python bench/bench_raster.py [--threads 2] [--repeats 7] [--quick]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads libgomp
os.environ.setdefault("GOMP_SPINCOUNT", "10000")  # a short spin, then sleep (dshgs/runtime.py)
import torch  # noqa: E402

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


def trained_scene(N: int, W: int, H: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(N, generator=g) - 0.5
    v = torch.rand(N, generator=g) - 0.5
    behind = (torch.rand(N, generator=g) < 0.3).float() * 0.6 * torch.rand(N, generator=g)
    z = 4 + 0.5 * torch.sin(6 * u) * torch.cos(5 * v) + behind
    means = torch.stack([u * z * 1.2, v * z * 1.2 * H / W, z], -1)
    spacing = ((4 * 1.2) ** 2 * H / W / N) ** 0.5
    scales = spacing * 0.5 * torch.exp(0.3 * torch.randn(N, 3, generator=g))
    scales[:, 2] *= 0.2  # flat, as trained surface Gaussians are
    quats = torch.randn(N, 4, generator=g) * 0.3 + torch.tensor([1.0, 0, 0, 0])
    opac = torch.sigmoid(torch.randn(N, generator=g) + 1.5)
    colors = torch.rand(N, 3, generator=g)
    K = torch.tensor([[W / 1.2, 0, W / 2], [0, W / 1.2, H / 2], [0, 0, 1]])
    return [means, quats, scales, opac, colors], torch.eye(4)[None], K[None]


SCENES = {"init": scene, "trained": trained_scene}


def time_ours(leaves, vm, K, W, H, repeats):
    """Forward+backward through `rasterize`: wall and process-CPU ms per repeat."""
    from dshgs.raster import rasterize

    walls, cpus = [], []
    info = {}
    for _ in range(repeats + 1):  # the first run warms caches and the allocator
        for t in leaves:
            t.grad = None
        t0, c0 = time.perf_counter(), time.process_time()
        out, alpha, meta = rasterize(*leaves, vm, K, W, H, backend="cpu")
        (out.sum() + alpha.sum()).backward()
        walls.append((time.perf_counter() - t0) * 1e3)
        cpus.append((time.process_time() - c0) * 1e3)
        info = {"backend": meta["backend"], "mean_alpha": float(alpha.detach().mean())}
    return walls[1:], cpus[1:], info


def time_kernels(leaves, vm, K, W, H, repeats):
    """Compiled compositing forward and backward alone (1 thread, thread-CPU ms), and
    the mean 1 + list position of each pixel's last contributing Gaussian."""
    from dshgs.raster import cpu as rcpu
    from dshgs.raster import cpu_ext

    ext = cpu_ext.load()
    with torch.no_grad():
        cov = rcpu.covariance(leaves[1].detach(), leaves[2].detach(), "cpp")
        p = rcpu.project(leaves[0].detach(), cov, leaves[3].detach(), vm, K, W, H, 0.01, 1e10,
                         0.3, "cpp")
    args = (p.means2d.contiguous(), p.conics.contiguous(), leaves[4].detach()[None].contiguous(),
            leaves[3].detach()[None].contiguous(), p.radii.to(torch.int32).contiguous(),
            p.depths.contiguous())
    render, T_final, last, offsets, ids, _ = ext.forward(*args, W, H)
    g_render, g_alpha = torch.ones_like(render), torch.ones_like(T_final)
    fwd, bwd = [], []
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for _ in range(repeats):
            c0 = time.thread_time()
            ext.forward(*args, W, H)
            c1 = time.thread_time()
            ext.backward(*args[:5], offsets, ids, T_final, last, g_render, g_alpha, W, H)
            c2 = time.thread_time()
            fwd.append((c1 - c0) * 1e3)
            bwd.append((c2 - c1) * 1e3)
    finally:
        torch.set_num_threads(n)
    return {"composite_fwd_cpu_ms": round(statistics.median(fwd), 2),
            "composite_bwd_cpu_ms": round(statistics.median(bwd), 2),
            "mean_last_position": round(float(last.float().mean()), 1)}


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
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="10k at 128x128 only")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "raster.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from dshgs.raster import cpu_ext
    from dshgs.raster.composite_torch import bin_gaussians
    from dshgs.raster.projection import covariance_from_quat_scale, project

    cpu_ext.load()  # compile outside the timings
    base = [(1_000, 128), (10_000, 128)] if args.quick else \
        [(1_000, 128), (10_000, 128), (10_000, 256), (100_000, 128), (100_000, 256)]
    cases = [("init", N, S) for N, S in base] + [("trained", 10_000, 128)]
    if not args.quick:
        cases.append(("trained", 100_000, 256))
    rows, table = [], []
    for scene_name, N, S in cases:
        leaves, vm, K = SCENES[scene_name](N, S, S)
        with torch.no_grad():
            p = project(leaves[0], covariance_from_quat_scale(leaves[1], leaves[2]), leaves[3], vm, K, S, S)
            ids, _, _ = bin_gaussians(p.means2d, p.radii, p.depths, S, S)
        row = {"scene": scene_name, "N": N, "width": S, "height": S,
               "intersections": int(ids.numel()),
               "mean_radius_px": float(p.radii[p.valid].float().mean())}
        leaves = [t.requires_grad_() for t in leaves]
        case = f"{scene_name} N={N // 1000}k {S}x{S}"
        if N * S * S <= 100_000 * 128 * 128:
            row["kernels_1thread"] = time_kernels(leaves, vm, K, S, S, args.repeats)
        for impl in ("cpp", "torch"):
            if impl == "torch" and (scene_name != "init" or N * S * S > 10_000 * 128 * 128) \
                    and not os.environ.get("BENCH_ALL"):
                continue  # the fallback is minutes here; BENCH_ALL=1 to run it anyway
            os.environ["DSHGS_RASTER"] = impl
            for threads in sorted({1, args.threads}) if impl == "cpp" else [args.threads]:
                torch.set_num_threads(threads)
                reps = args.repeats if impl == "cpp" else 1
                walls, cpus, info = time_ours(leaves, vm, K, S, S, reps)
                key = impl if threads == args.threads else f"{impl}_{threads}thread"
                row[key] = {"fwd_bwd_ms": round(min(walls), 2), "cpu_ms": round(min(cpus), 2),
                            "fwd_bwd_ms_median": round(statistics.median(walls), 2),
                            "cpu_ms_median": round(statistics.median(cpus), 2),
                            "threads": threads, **info}
                table.append({"stage": "raster", "backend": info["backend"],
                              "case": f"{case} fwd+bwd, {threads} thread(s)",
                              "seconds": [round(w / 1e3, 5) for w in walls],
                              "metric": "cpu_s", "value": [round(c / 1e3, 5) for c in cpus],
                              "notes": f"process CPU s in value; {row['intersections']} "
                                       f"tile-Gaussian pairs", "repeats": reps, "device": "cpu"})
                print(f"{case:>22} {info['backend']:>9} {threads} thr: {min(walls):8.1f} ms wall, "
                      f"{min(cpus):8.1f} ms cpu (median {statistics.median(cpus):.1f})", flush=True)
            torch.set_num_threads(args.threads)
        os.environ.pop("DSHGS_RASTER", None)
        if scene_name == "init" and N * S * S <= 1_000 * 128 * 128:  # dense: O(N * pixels) memory
            wall, cpu = time_reference(leaves, vm, K, S, S)
            row["dense_reference_f64"] = {"fwd_bwd_ms": round(wall, 1), "cpu_ms": round(cpu, 1)}
            table.append({"stage": "raster", "backend": "dense-f64-reference",
                          "case": f"{case} fwd+bwd, {args.threads} thread(s)",
                          "seconds": round(wall / 1e3, 4), "metric": "cpu_s",
                          "value": round(cpu / 1e3, 4), "repeats": 1, "device": "cpu"})
            print(f"{case:>22} dense f64: {wall:8.1f} ms wall", flush=True)
        rows.append(row)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"threads": args.threads, "repeats": args.repeats, "machine": platform.machine(),
            "cpus": os.cpu_count(), "load_avg": os.getloadavg(), "torch": torch.__version__,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "when": time.strftime("%Y-%m-%d %H:%M:%S")}
    out.write_text(json.dumps({"table_rows": table, "meta": meta, "results": rows}, indent=2))
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
