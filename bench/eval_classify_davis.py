"""Stage 03 on the 8 DAVIS clips: 01 (classical masks) -> 02 (classical matches) -> 03, run as
library functions; J and F of the dynamic masks against the DAVIS ground truth, per clip and
mean, with per-pair timing. Writes bench/results/classify_davis.json.

    .venv/bin/python bench/eval_classify_davis.py [--clips a,b] [--set criterion=density ...]
        [--cache DIR] [--matcher dense|dense-direct|sift] [--delta auto|3] [--max-side 480]

--delta auto chooses each clip's Δt as stage 02 does by default (dshgs.match.delta).

Stage 01/02 outputs are cached under --cache (default /tmp/dshgs_bench_classify) so that
classifier settings can be compared without recomputing them.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import time
from pathlib import Path

import cv2
import numpy as np

from types import SimpleNamespace

from dshgs.motion.twoview import ClassifyResult, classify_sequence, decide
from dshgs.eval.metrics import boundary_f, jaccard
from dshgs.masks import get_backend, load_frames
from dshgs.motion.twoview.config import ClassifyConfig
from dshgs.params import configure

CLIPS = ["blackswan", "bmx-trees", "breakdance", "camel", "car-roundabout", "car-shadow", "dog",
         "horsejump-high"]
ROOT = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    return Path(os.environ.get("DSHGS_DATA", ROOT.parent / "shared" / "data")) / "davis"


def _matcher(name: str, hop: int = 1):
    if name in ("dense", "dense-direct"):  # dense = stage 02's default (chained flows)
        from dshgs.match.dense import DenseFlowMatcher
        return DenseFlowMatcher(chain=name == "dense", hop=hop)
    from dshgs.match.sift import SiftMatcher
    return SiftMatcher()


def upstream(clip: str, cache: Path, matcher: str, delta: int, max_side: int,
             frame_paths: list[Path] | None = None, hop: int = 1) -> dict:
    """Stage 01 id maps and stage 02 pairs for one clip (cached), both on the frames at
    `max_side` as the pipeline's source (max_side 480 by default) gives them. frame_paths:
    the clip's frames (default: the DAVIS clip's frames/*.jpg)."""
    tag = {"dense": "densechain", "dense-direct": "dense"}.get(matcher, matcher)
    path = cache / f"{clip}_{tag}_d{delta}{f'h{hop}' if hop > 1 else ''}_s{max_side}_m{max_side}.npz"
    if frame_paths is None:
        frame_paths = sorted((data_root() / clip / "frames").glob("*.jpg"))
    frames = load_frames(frame_paths, max_side)
    if path.is_file():
        z = np.load(path, allow_pickle=True)
        return {"frames": frames, "ids": z["ids"], "pairs": list(z["pairs"]),
                "t_masks": float(z["t_masks"]), "t_match": z["t_match"].tolist()}
    t0 = time.perf_counter()
    other = sorted(cache.glob(f"{clip}_*_d*_s{max_side}*.npz"))
    if other:  # the masks do not depend on delta: reuse them
        z = np.load(other[0], allow_pickle=True)
        ids, t_masks = z["ids"], float(z["t_masks"])
    else:
        ids = get_backend("classical").run(frames).ids
        t_masks = time.perf_counter() - t0
    m = _matcher(matcher, hop)
    pairs, t_match = [], []
    for i in range(len(frames) - delta):
        t0 = time.perf_counter()
        if hasattr(m, "match_in_sequence"):  # as stage 02 calls it (chained flows)
            r = m.match_in_sequence(i, i + delta, lambda t: frames[t], seed=i)
        else:
            r = m.match(frames[i], frames[i + delta], seed=i)
        t_match.append(time.perf_counter() - t0)
        pairs.append({"i": i, "j": i + delta, "ptsA": r.ptsA, "ptsB": r.ptsB,
                      "certainty": r.certainty})
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, ids=ids, pairs=np.array(pairs, dtype=object), t_masks=t_masks,
             t_match=np.array(t_match))
    return {"frames": frames, "ids": ids, "pairs": pairs, "t_masks": t_masks, "t_match": t_match}


def evaluate(clip: str, up: dict, params: dict, log) -> dict:
    frames = up["frames"]
    H, W = frames[0].shape[:2]
    t0 = time.perf_counter()
    res = classify_sequence(list(up["ids"]), up["pairs"], None, K_known=False,
                            frame_size=(W, H), image=lambda t: frames[t],
                            cfg=configure(ClassifyConfig, **params), log=log)
    t_cls = time.perf_counter() - t0
    gts = sorted((data_root() / clip / "masks").glob("*.png"))
    J, F, per_frame = [], [], []

    def full(m: np.ndarray, gt: np.ndarray) -> np.ndarray:  # prediction at the GT's size
        return cv2.resize(m.astype(np.uint8), gt.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0

    for t, g in enumerate(gts):
        gt = cv2.imread(str(g), cv2.IMREAD_GRAYSCALE) > 127
        pred = full(res.mask(t), gt)
        J.append(jaccard(pred, gt))
        F.append(boundary_f(pred, gt))
        per_frame.append(round(J[-1], 3))
    models = [p["model"] for p in res.pairs]
    # the same pair fits, decided by each criterion (decisions are cheap, fits are not)
    by_crit = {}
    for crit in ("density", "ratio", "both"):
        pc = dataclasses.replace(res.params, criterion=crit)
        dyn = set()
        for s in res.scores:
            d = SimpleNamespace(pairs_used=s["pairs_used"], n_all=s["matches"],
                                n_cons=s["consistent"], density_rel=s["density_rel"],
                                ratio=s["ratio"])
            if decide(d, s["bias_hit"], pc)[0] == "dynamic":
                dyn.add(s["id"])
        alt = ClassifyResult(res.scores, res.pairs, dyn, res.id_maps, pc, res.frame_size)
        by_crit[crit] = float(np.mean([jaccard(full(alt.mask(t), gt), gt) for t, gt in
                                       enumerate(cv2.imread(str(g), 0) > 127 for g in gts)]))
    return {"J": float(np.mean(J)), "F": float(np.mean(F)), "frames": len(gts),
            "J_by_criterion": by_crit, "J_per_frame": per_frame,
            "instances": len(res.scores), "dynamic_instances": len(res.dynamic),
            "pair_models": {k: models.count(k) for k in sorted(set(models))},
            "notes": res.notes,
            "seconds_per_pair_classify": float(np.mean([p["seconds"] for p in res.pairs])),
            "seconds_classify_total": t_cls,
            "seconds_per_pair_match": float(np.mean(up["t_match"])),
            "seconds_masks_total": up["t_masks"],
            "dynamic": [s for s in res.scores if s["verdict"] == "dynamic"][:20]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=",".join(CLIPS))
    ap.add_argument("--set", nargs="*", default=[], help="classifier params key=value")
    ap.add_argument("--cache", default="/tmp/dshgs_bench_classify")
    ap.add_argument("--matcher", default="dense")
    ap.add_argument("--delta", default="auto", help="auto (stage 02's default) or an integer")
    ap.add_argument("--max-side", type=int, default=480)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "classify_davis.json"))
    a = ap.parse_args()
    if not data_root().is_dir():
        raise SystemExit(f"no DAVIS data at {data_root()} (set DSHGS_DATA)")
    params = {}
    for kv in a.set:
        k, v = kv.split("=", 1)
        params[k] = json.loads(v) if v[:1] in "0123456789-[{" or v in ("true", "false") else v
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    log = logging.getLogger("bench")
    out = {"matcher": a.matcher, "delta": a.delta, "mask_max_side": a.max_side,
           "params": params, "clips": {}}
    deltas = {}
    for clip in a.clips.split(","):
        delta, hop = a.delta, 1
        if delta == "auto":  # stage 02's rule with its defaults (delta_span, chain_step hops)
            from dshgs.match.delta import auto_delta
            frames = load_frames(sorted((data_root() / clip / "frames").glob("*.jpg")),
                                 a.max_side)
            delta, step, hop = auto_delta(len(frames), lambda t: frames[t], chained=a.matcher == "dense")
            print(f"{clip}: motion {100 * step:.2f}% of the side per frame -> delta {delta}, hop {hop}")
        deltas[clip] = int(delta)
        up = upstream(clip, Path(a.cache), a.matcher, int(delta), a.max_side, hop=hop)
        r = evaluate(clip, up, params, log)
        r["delta"], r["hop"] = int(delta), hop
        out["clips"][clip] = r
        print(f"{clip:16s} J {r['J']:.3f} F {r['F']:.3f} dyn {r['dynamic_instances']}/"
              f"{r['instances']} models {r['pair_models']} "
              f"{1000 * r['seconds_per_pair_classify']:.0f} ms/pair "
              f"J by criterion {json.dumps({k: round(v, 3) for k, v in r['J_by_criterion'].items()})}",
              flush=True)
    out["mean"] = {"J": float(np.mean([c["J"] for c in out["clips"].values()])),
                   "F": float(np.mean([c["F"] for c in out["clips"].values()])),
                   "J_by_criterion": {k: float(np.mean([c["J_by_criterion"][k]
                                                         for c in out["clips"].values()]))
                                      for k in ("density", "ratio", "both")}}
    print(f"{'mean':16s} J {out['mean']['J']:.3f} F {out['mean']['F']:.3f} "
          f"J by criterion {out['mean']['J_by_criterion']}")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
