"""Stage 03 on `dshgs.synth` scenes (courtyard, still, tripod) as the pipeline runs it:
classical masks -> dense classical matches (chained flows, Δt auto unless --delta) ->
classifier with the intrinsics unknown (self-calibrated focal; --true-K to pass the
scene's K), J against the exact ground-truth masks and the number of dynamic pixels.
Writes bench/results/classify_synth.json.

    .venv/bin/python bench/eval_classify_synth.py [--frames 24] [--delta auto|2] [--true-K]
        [--set k=v ...]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from dshgs.motion.twoview import classify_sequence
from dshgs.eval.metrics import jaccard
from dshgs.masks import get_backend, load_frames
from dshgs.match.delta import auto_delta
from dshgs.match.dense import DenseFlowMatcher
from dshgs.synth import generate
from dshgs.motion.twoview.config import ClassifyConfig
from dshgs.params import configure

ROOT = Path(__file__).resolve().parents[1]


def run(scene: str, work: Path, frames: int, delta, params: dict, true_K: bool = False,
        size=(256, 144)) -> dict:
    d = work / f"{scene}_{frames}_{size[0]}x{size[1]}"
    if not (d / "cameras.json").is_file():
        generate(scene, d, frames=frames, size=size, seed=0)
    imgs = load_frames(sorted((d / "frames").glob("*.png")))
    cam = json.loads((d / "cameras.json").read_text())
    ids = get_backend("classical").run(imgs).ids
    step, hop = None, 1
    if delta == "auto":
        delta, step, hop = auto_delta(len(imgs), lambda t: imgs[t])
    m = DenseFlowMatcher(hop=hop)
    pairs = []
    for i in range(len(imgs) - delta):
        r = m.match_in_sequence(i, i + delta, lambda t: imgs[t], seed=i)
        pairs.append({"i": i, "j": i + delta, "ptsA": r.ptsA, "ptsB": r.ptsB,
                      "certainty": r.certainty})
    t0 = time.perf_counter()
    res = classify_sequence(list(ids), pairs, np.array(cam["K"]) if true_K else None,
                            K_known=true_K,
                            frame_size=(cam["width"], cam["height"]),
                            image=lambda t: imgs[t], cfg=configure(ClassifyConfig, **params))
    dt = time.perf_counter() - t0
    J, dyn = [], 0
    for t in range(len(imgs)):
        gt = cv2.imread(str(d / "masks" / f"{t:05d}.png"), cv2.IMREAD_GRAYSCALE) > 127
        p = res.mask(t)
        dyn += int(p.sum())
        J.append(jaccard(p, gt))
    return {"J": float(np.mean(J)), "dynamic_px": dyn, "notes": res.notes, "delta": int(delta),
            "motion_per_frame": step, "true_focal": cam["K"][0][0],
            "focal": None if res.focal is None else res.focal["focal"],
            "dynamic_instances": len(res.dynamic), "instances": len(res.scores),
            "seconds_per_pair_classify": dt / max(len(pairs), 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="16,24", help="comma-separated frame counts")
    ap.add_argument("--delta", default="auto")
    ap.add_argument("--true-K", action="store_true")
    ap.add_argument("--sizes", default="256x144", help="comma-separated WxH")
    ap.add_argument("--work", default="/tmp/dshgs_bench_synth")
    ap.add_argument("--set", nargs="*", default=[])
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "classify_synth.json"))
    a = ap.parse_args()
    params = {k: json.loads(v) if v[:1] in "0123456789-[" else v
              for k, v in (kv.split("=", 1) for kv in a.set)}
    delta = a.delta if a.delta == "auto" else int(a.delta)
    out = {"what": __doc__.splitlines()[0], "params": params, "frames": a.frames,
           "delta": a.delta, "true_K": a.true_K, "scenes": {}, "table_rows": []}
    for size, frames in [(s, int(f)) for s in a.sizes.split(",") for f in a.frames.split(",")]:
        wh = tuple(int(v) for v in size.split("x"))
        for scene in ("courtyard", "still", "tripod"):
            r = run(scene, Path(a.work), frames, delta, params, a.true_K, wh)
            out["scenes"][f"{scene}_{size}_x{frames}"] = r
            out["table_rows"].append({
                "stage": "03_classify", "backend": "classical",
                "case": f"synth {scene} {size} x{frames} (delta {r['delta']}, "
                        f"{'true K' if a.true_K else 'K unknown'})",
                "seconds": round(r["seconds_per_pair_classify"], 4), "metric": "J",
                "value": round(r["J"], 3), "notes": f"{r['dynamic_px']} dynamic px",
                "device": "cpu"})
            print(f"{scene:10s} {size} x{frames} J {r['J']:.3f} dynamic px {r['dynamic_px']} delta "
                  f"{r['delta']} focal {r['focal']} (true {r['true_focal']:.1f}) "
                  f"({r['dynamic_instances']}/{r['instances']})", flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
