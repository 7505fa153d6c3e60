"""Stage 03 on `dshgs.synth` scenes (courtyard, still, tripod): classical masks -> dense
classical matches -> classifier, J against the exact ground-truth masks and the number of
dynamic pixels. Writes bench/results/classify_synth.json.

    .venv/bin/python bench/eval_classify_synth.py [--frames 24] [--delta 2] [--set k=v ...]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from dshgs.classify import classify_sequence
from dshgs.eval.metrics import jaccard
from dshgs.masks import get_backend, load_frames
from dshgs.match.dense import DenseFlowMatcher
from dshgs.synth import generate

ROOT = Path(__file__).resolve().parents[1]


def run(scene: str, work: Path, frames: int, delta: int, params: dict) -> dict:
    d = work / scene
    if not (d / "cameras.json").is_file():
        generate(scene, d, frames=frames, size=(256, 144), seed=0)
    imgs = load_frames(sorted((d / "frames").glob("*.png")))
    cam = json.loads((d / "cameras.json").read_text())
    ids = get_backend("classical").run(imgs).ids
    m = DenseFlowMatcher()
    pairs = []
    for i in range(len(imgs) - delta):
        r = m.match(imgs[i], imgs[i + delta], seed=i)
        pairs.append({"i": i, "j": i + delta, "ptsA": r.ptsA, "ptsB": r.ptsB})
    t0 = time.perf_counter()
    res = classify_sequence(list(ids), pairs, np.array(cam["K"]), K_known=True,
                            frame_size=(cam["width"], cam["height"]),
                            image=lambda t: imgs[t], params=params)
    dt = time.perf_counter() - t0
    J, dyn = [], 0
    for t in range(len(imgs)):
        gt = cv2.imread(str(d / "masks" / f"{t:05d}.png"), cv2.IMREAD_GRAYSCALE) > 127
        p = res.mask(t)
        dyn += int(p.sum())
        J.append(jaccard(p, gt))
    return {"J": float(np.mean(J)), "dynamic_px": dyn, "notes": res.notes,
            "dynamic_instances": len(res.dynamic), "instances": len(res.scores),
            "seconds_per_pair_classify": dt / max(len(pairs), 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--delta", type=int, default=2)
    ap.add_argument("--work", default="/tmp/dshgs_bench_synth")
    ap.add_argument("--set", nargs="*", default=[])
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "classify_synth.json"))
    a = ap.parse_args()
    params = {k: json.loads(v) if v[:1] in "0123456789-[" else v
              for k, v in (kv.split("=", 1) for kv in a.set)}
    out = {"params": params, "frames": a.frames, "delta": a.delta, "scenes": {}}
    for scene in ("courtyard", "still", "tripod"):
        r = run(scene, Path(a.work), a.frames, a.delta, params)
        out["scenes"][scene] = r
        print(f"{scene:10s} J {r['J']:.3f} dynamic px {r['dynamic_px']} "
              f"({r['dynamic_instances']}/{r['instances']}) {r['notes'][1:]}", flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
