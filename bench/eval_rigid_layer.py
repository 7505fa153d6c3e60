"""Stage 06's rigid layer (issue 45) on the synth `rigidbox` scene: the cart as 3D Gaussians on
its pose track against the all-4D dynamic layer, with the track exact or perturbed.

    OMP_NUM_THREADS=1 taskset -c 1 python bench/eval_rigid_layer.py      (or `make bench`)

Inputs from ground truth (tests/rigid_testscene.py: GT cameras, a GT-built static layer, GT
masks and instances, 04's rigid.json with the cart's GT track or one perturbed by a random
rotation of `--rot` degrees and a shift of `--trans` m per frame). Per run: PSNR on the
cart's and the blob's pixels (mean and worst frame), dynamic parameters (4D + rigid), the
06 time, and the fitted track's error after 06 (one constant object-frame gauge aligned).
Writes bench/results/rigid_layer.json (`table_rows`, bench/README.md).
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "lib"), str(ROOT / "tests")]  # the GT inputs are the tests' (rigid_testscene)

import numpy as np
import torch

from dshgs import io
from dshgs.geometry.epipolar import rotation_error_deg
from dshgs.stage import Context
from dshgs.synth.matches import instance_maps, mover_ids

from rigid_testscene import make_rigid_inputs, perturbed  # noqa: E402
from stage_module import stage_module  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "rigid_layer.json"


def object_psnr(out: Path, frames: list[Path], ids: list[np.ndarray], oid: int) -> tuple[float, float]:
    se = n = 0.0
    worst = np.inf
    for f, path in enumerate(frames):
        m = ids[f] == oid
        if not m.any():
            continue
        gt = io.read_image(path).astype(np.float64) / 255
        r = io.read_image(out / "render" / f"{f:05d}.png").astype(np.float64) / 255
        e = float(((r - gt) ** 2)[m].sum())
        se, n = se + e, n + 3 * m.sum()
        worst = min(worst, 10 * np.log10(3 * m.sum() / max(e, 1e-12)))
    return 10 * np.log10(n / max(se, 1e-12)), worst


def track_error(Q: np.ndarray, gt: np.ndarray) -> dict:
    """Worst rotation (deg) and translation (m) of Q_f G against gt_f, G the one constant
    object-frame change that aligns them (the object's own frame is a free choice)."""
    M = [np.linalg.inv(Q[f]) @ gt[f] for f in range(len(gt))]
    U, _, Vt = np.linalg.svd(sum(m[:3, :3] for m in M))
    G = np.eye(4)
    G[:3, :3], G[:3, 3] = U @ Vt, np.mean([m[:3, 3] for m in M], 0)
    rot = [rotation_error_deg((Q[f] @ G)[:3, :3], gt[f][:3, :3]) for f in range(len(gt))]
    tr = [float(np.linalg.norm((Q[f] @ G)[:3, 3] - gt[f][:3, 3])) for f in range(len(gt))]
    path = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    return {"rot_max_deg": float(max(rot)), "trans_max_m": float(max(tr)), "trans_max_frac_path": max(tr) / path}


def run(inputs: dict, out: Path, params: dict) -> dict:
    st = stage_module("06_dynamic")
    p = dict(st.PARAMS)
    p.update(params)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    t0 = time.perf_counter()
    ctx = Context(out=out, inputs={k: inputs[k] for k in st.INPUTS if k in inputs}, params=p,
                  log=logging.getLogger("rigid_layer"), show_progress=False)
    st.run(ctx)
    return {"seconds": time.perf_counter() - t0, "metrics": io.read_json(out / "metrics.json")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--size", type=int, nargs=2, default=[160, 90])
    ap.add_argument("--iterations", type=int, default=1200)
    ap.add_argument("--rot", type=float, default=2.0)
    ap.add_argument("--trans", type=float, default=0.05)
    ap.add_argument("--work", type=Path, default=Path("/tmp/dshgs-rigid-layer"))
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args()
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING)
    rows, cases = [], {}
    base = {"iterations": a.iterations, "refine_stop": int(0.75 * a.iterations)}
    for track in ("exact", "perturbed"):
        work = a.work / track
        shutil.rmtree(work, ignore_errors=True)
        rot, tr = (0.0, 0.0) if track == "exact" else (a.rot, a.trans)
        inputs = make_rigid_inputs(work, frames=a.frames, size=tuple(a.size), rot_deg=rot, trans=tr)
        spec, gt = inputs["spec"], inputs["gt_poses"]
        frames = sorted((Path(inputs["source"]) / "frames").glob("*.png"))
        ids, (cart, blob) = instance_maps(spec), mover_ids(spec)[:2]
        runs = {"all-4D": {"rigid": False}, "rigid layer": {"rigid": True}, "rigid layer, track fixed":
                {"rigid": True, "rigid_lr_rot": 0.0, "rigid_lr_trans": 0.0}}
        if track == "exact":
            runs.pop("rigid layer, track fixed")
        for name, extra in runs.items():
            r = run(inputs, work / name.replace(" ", "_").replace(",", ""), {**base, **extra})
            m = r["metrics"]
            row = {"seconds": r["seconds"], "train_seconds": m["train_seconds"],
                   "cart_psnr": object_psnr(work / name.replace(" ", "_").replace(",", ""), frames, ids, cart),
                   "blob_psnr": object_psnr(work / name.replace(" ", "_").replace(",", ""), frames, ids, blob),
                   "dynamic_parameters": m["dynamic_parameters"], "four_d_gaussians": m["dynamic_gaussians"],
                   "rigid": m["rigid"]}
            if m["rigid"]["objects"]:
                d = io.read_npz(work / name.replace(" ", "_").replace(",", "") / "dynamic.npz")
                Q = d["rigid_object_to_world"][0].astype(np.float64)
                Q[:, :3, 3] = Q[:, :3, 3] / float(d["norm_scale"]) + d["norm_center"]
                row["track_after"] = track_error(Q, gt)
                P0 = np.asarray(io.read_json(Path(inputs["04_sfm"]) / "rigid.json")["objects"][0]["object_to_world"])
                row["track_before"] = track_error(P0, gt)
            cases[f"{track}/{name}"] = row
            case = f"synth rigidbox {a.size[0]}x{a.size[1]}, {a.frames} frames, {track} track"
            rows.append({"stage": "06_dynamic", "backend": name, "case": case, "seconds": [round(r["seconds"], 1)],
                         "metric": "cart PSNR (dB)", "value": round(row["cart_psnr"][0], 2),
                         "notes": (f"worst {row['cart_psnr'][1]:.2f}; blob {row['blob_psnr'][0]:.2f}; dynamic params "
                                   f"{row['dynamic_parameters']['total']} (rigid {row['dynamic_parameters']['rigid']})"
                                   + (f"; track after {row['track_after']['rot_max_deg']:.2f} deg / "
                                      f"{100 * row['track_after']['trans_max_frac_path']:.2f} % path"
                                      if "track_after" in row else "")),
                         "repeats": 1, "device": "cpu"})
            print(json.dumps(rows[-1]), flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps({"table_rows": rows, "cases": cases, "frames": a.frames, "size": a.size,
                                 "iterations": a.iterations}, indent=1, default=float))


if __name__ == "__main__":
    main()
