"""kNN initial scales: the k-d tree `knn_mean_distance` against the exact all-pairs form
it replaced (torch.cdist in 2048-row float64 chunks), time and peak memory.

    .venv/bin/python bench/bench_knn.py [--sizes 20000 150000] [--threads 2] [--old-max 20000]

Each case runs in a fresh subprocess so that its peak RSS (ru_maxrss, minus the RSS after
the imports and the input) is its own. The cloud is a noisy surface-like one (SfM-like:
points on a few planes plus noise). Writes bench/results/knn.json with table_rows. Timings
are of a shared 2-core machine: noisy, quote medians.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "results" / "knn.json"


def cloud(n: int, seed: int = 0):
    import numpy as np

    rng = np.random.default_rng(seed)
    planes = rng.integers(0, 4, n)
    uv = rng.uniform(-1, 1, (n, 2))
    pts = np.zeros((n, 3))
    pts[:, 0], pts[:, 1] = uv[:, 0], uv[:, 1]
    pts[:, 2] = planes * 0.5 + 0.01 * rng.normal(size=n)
    return pts


def old_knn(points, k: int = 3, chunk: int = 2048):
    """The exact all-pairs form (main before issue 20), for the comparison only."""
    import torch

    n = points.shape[0]
    k = min(k, n - 1)
    p = points.double()
    out = torch.empty(n, dtype=torch.float64)
    for s in range(0, n, chunk):
        d2 = torch.cdist(p[s:s + chunk], p).pow_(2)
        rows = torch.arange(s, min(s + chunk, n))
        d2[rows - s, rows] = float("inf")
        out[s:s + chunk] = d2.topk(k, dim=1, largest=False).values.mean(1)
    return out.clamp_min(1e-7).sqrt()


def worker(kind: str, n: int, threads: int) -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    sys.path.insert(0, str(ROOT / "lib"))
    import scipy.spatial  # noqa: F401  (its import is not the query's time)
    from dshgs.gaussians.model import knn_mean_distance

    pts = torch.from_numpy(cloud(n))
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    d = knn_mean_distance(pts) if kind == "kdtree" else old_knn(pts)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    np.save(f"/tmp/knn_{kind}_{n}.npy", d.numpy())
    return {"kind": kind, "n": n, "seconds": round(wall, 3), "peak_extra_mb": round((peak - base) / 1024, 1)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[10000, 20000, 150000])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--old-max", type=int, default=20000,
                    help="run the all-pairs form only up to this many points (it is O(N^2))")
    ap.add_argument("--worker", nargs=2)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(worker(a.worker[0], int(a.worker[1]), a.threads)))
        return
    import numpy as np

    rows, table = [], []
    for n in a.sizes:
        res = {}
        for kind in (("kdtree", "allpairs") if n <= a.old_max else ("kdtree",)):
            r = subprocess.run([sys.executable, __file__, "--worker", kind, str(n), "--threads", str(a.threads)],
                               capture_output=True, text=True, check=True)
            res[kind] = json.loads(r.stdout.strip().splitlines()[-1])
            rows.append(res[kind])
            print(res[kind], flush=True)
        err = None
        if "allpairs" in res:
            x, y = np.load(f"/tmp/knn_kdtree_{n}.npy"), np.load(f"/tmp/knn_allpairs_{n}.npy")
            err = float(np.max(np.abs(x - y) / y))
            res["kdtree"]["max_rel_diff_vs_allpairs"] = err
        for kind, r in res.items():
            table.append({"stage": "05_static", "backend": f"knn-{kind}", "case": f"{n} points, k=3",
                          "seconds": r["seconds"], "peak_mb": r["peak_extra_mb"],
                          "metric": "max_rel_diff" if kind == "kdtree" and err is not None else "",
                          "value": err if kind == "kdtree" else None,
                          "notes": f"{a.threads} threads; peak = RSS above the input; shared machine"})
        for n_ in ("kdtree", "allpairs"):
            Path(f"/tmp/knn_{n_}_{n}.npy").unlink(missing_ok=True)
    old = [r for r in rows if r["kind"] == "allpairs"]
    extrapolated = None
    if len(old) >= 2 and max(a.sizes) > a.old_max:
        # all-pairs: time ~ N^2 by construction (the fitted exponent, noisy on a shared
        # machine, is kept for reference); memory = two 2048 x N float64 blocks (cdist and
        # its square), as measured at the small sizes
        (n0, t0), (n1, t1) = (old[0]["n"], old[0]["seconds"]), (old[-1]["n"], old[-1]["seconds"])
        e = float(np.log(t1 / t0) / np.log(n1 / n0))
        N = max(a.sizes)
        extrapolated = {"n": N, "fitted_time_exponent": round(e, 2),
                        "seconds_at_exponent_2": round(t1 * (N / n1) ** 2, 1),
                        "block_mb": round(2 * 2048 * N * 8 / 2**20, 1)}
    OUT.write_text(json.dumps({"allpairs_extrapolated": extrapolated, "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                               "machine": f"{os.cpu_count()} CPUs, {platform.machine()}, load {os.getloadavg()[0]:.1f}",
                               "table_rows": table, "results": rows}, indent=2) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
