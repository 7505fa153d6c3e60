"""The rigidity fit (motion/rigidity.py) on the synth `rigidbox` scene: per object the verdict,
the residual against the static tracks' noise, the pose errors against the exact ground
truth, and the fit's time, for exact matches and for matches with Gaussian jitter.

    PYTHONPATH=lib OMP_NUM_THREADS=1 taskset -c 1 python bench/eval_rigid.py [--noise 0 0.1 0.3]

Writes bench/results/rigid.json (`table_rows`, bench/README.md). The stage-06 comparison the
issue asks for (all-4D vs a rigid layer: dynamic-pixel PSNR, parameters, the 06 time split)
needs the rigid layer in 06, which is not built: this measures the fit alone.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from dshgs.geometry.epipolar import rotation_error_deg
from dshgs.motion.multiview.tracks import chain_tracks
from dshgs.motion.rigidity import fit_rigid, static_noise
from dshgs.synth import build_scene
from dshgs.synth.matches import exact_pairs, mover_ids

OUT = Path(__file__).resolve().parent / "results" / "rigid.json"
GROUND = (np.array([0.0, 0.0, 1.0]), 0.0)


def pose_errors(P: np.ndarray, gt: np.ndarray) -> dict:
    """Rotation since frame 0 (deg) and the GT box centre carried by the fitted poses (x the
    path length), worst and mean over frames."""
    rot = [rotation_error_deg(P[f][:3, :3] @ P[0][:3, :3].T, gt[f][:3, :3] @ gt[0][:3, :3].T)
           for f in range(len(gt))]
    c0 = np.linalg.inv(P[0]) @ gt[0][:, 3]
    track = np.stack([P[f] @ c0 for f in range(len(gt))])[:, :3]
    path = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    err = np.linalg.norm(track - gt[:, :3, 3], axis=1) / path
    return {"rot_max_deg": float(max(rot)), "rot_mean_deg": float(np.mean(rot)),
            "trans_max_frac_path": float(err.max()), "trans_mean_frac_path": float(err.mean()),
            "path_m": path}


def run_case(spec, noise_px: float, seed: int) -> dict:
    pairs, ids = exact_pairs(spec, per_box=600, ground=600, noise_px=noise_px, seed=seed)
    tracks = chain_tracks(pairs, ids, (spec.width, spec.height), max_len=5, per_start=1500)
    movers = mover_ids(spec)
    static = ~np.isin(tracks.region, movers)
    t0 = time.perf_counter()
    noise = static_noise(tracks.xy[static], tracks.frame[static], spec.world_to_camera, spec.K)
    out = {"noise_px_matches": noise_px, "static_noise_px": noise,
           "noise_seconds": time.perf_counter() - t0, "objects": {}}
    for name, oid, k in (("cart", movers[0], 0), ("blob", movers[1], 1)):
        sel = tracks.region == oid
        t0 = time.perf_counter()
        res = fit_rigid(oid, tracks.xy[sel], tracks.frame[sel], spec.K, spec.world_to_camera, GROUND, noise)
        row = {"verdict": res.verdict, "model": res.model, "bic": res.bic, "why": res.why, "residual_px": res.residual_px, "ratio": res.ratio,
               "tracks": res.tracks, "fitted_frames": len(res.fitted_frames),
               "fit_seconds": time.perf_counter() - t0}
        if res.object_to_world is not None:
            row.update(pose_errors(res.object_to_world, spec.movers[k].poses))
        out["objects"][name] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--noise", type=float, nargs="*", default=[0.0, 0.1, 0.3])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--size", type=int, nargs=2, default=[320, 180])
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args()
    spec = build_scene("rigidbox", frames=a.frames, size=tuple(a.size))
    cases = [run_case(spec, n, seed=0) for n in a.noise]
    rows = []
    for c in cases:
        for name, r in c["objects"].items():
            case = f"synth rigidbox {name}, {a.size[0]}x{a.size[1]}, {a.frames} frames, match noise {c['noise_px_matches']:g} px"
            rows.append({"stage": "rigidity fit", "backend": "object SfM", "case": case,
                         "seconds": [round(r["fit_seconds"], 2)], "metric": "verdict", "value": r["verdict"],
                         "notes": (f"{r['model']}, ratio {r['ratio']:.2f}" if r["ratio"] is not None else r["why"])
                         + (f"; rot max {r['rot_max_deg']:.2f} deg, trans max {100 * r['trans_max_frac_path']:.2f} "
                            f"% path" if "rot_max_deg" in r else ""),
                         "repeats": 1, "device": "cpu"})
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps({"table_rows": rows, "cases": cases, "frames": a.frames, "size": a.size},
                                indent=1, default=float))
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
