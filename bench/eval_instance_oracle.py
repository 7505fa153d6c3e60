"""Issue 18: how much of the DAVIS mask error is stage 01's instances, how much the verdicts.

    .venv/bin/python bench/eval_instance_oracle.py [--store CLIP=STORE ...] [--artifacts artifacts]
        [--data ../shared/data/davis]

For each clip, from a store of a finished `dshgs run SOURCE --name davis-CLIP` (its
`latest.json` names the artifacts; without --store, every davis-* run through 04 in
--artifacts, as bench/eval_davis_e2e.py leaves them): the final masks' J (stage 04's `masks/`) against the
ground truth, and the instance oracle's J: every (stage-01 instance, frame) more than half
inside the ground truth called dynamic (eval.metrics.instance_oracle), the best any verdict
per instance and frame could reach with those instances. Results:
bench/results/instance_oracle.json.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "lib"))

from dshgs import io  # noqa: E402
from dshgs.eval.metrics import instance_oracle, jaccard  # noqa: E402
from dshgs.artifacts import read_id_maps  # noqa: E402


def clip_row(clip: str, store: Path, data: Path) -> dict:
    run = store / f"davis-{clip}"
    keys = json.loads((run / "latest.json").read_text())["keys"]
    ids = read_id_maps(run / "01_sam2" / keys["01_sam2"])
    final = sorted((run / "04_sfm" / keys["04_sfm"] / "masks").glob("*.png"))
    gts = sorted((data / clip / "masks").glob("*.png"))
    if not (len(ids) == len(final) == len(gts)) or not ids:
        raise SystemExit(f"{run}: {len(ids)} id maps, {len(final)} final masks, {len(gts)} ground truths; "
                         "run the clip through 04_sfm first")
    j_final, j_oracle = [], []
    for idm, pm, pg in zip(ids, final, gts):
        m = io.read_mask(pm)
        g = cv2.resize(io.read_mask(pg).astype(np.uint8), m.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
        j_final.append(jaccard(m, g))
        j_oracle.append(jaccard(instance_oracle(idm, g), g))
    return {"clip": clip, "frames": len(ids), "J_final": round(float(np.mean(j_final)), 3),
            "J_instance_oracle": round(float(np.mean(j_oracle)), 3), "keys": {k: keys[k] for k in ("01_sam2", "04_sfm")}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--store", nargs="*", default=[], help="CLIP=STORE, the store its davis-CLIP run is in")
    ap.add_argument("--artifacts", default=str(ROOT / "artifacts"), help="the store to scan without --store")
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "davis"))
    a = ap.parse_args()
    specs = list(a.store)
    if not specs:
        for run in sorted(Path(a.artifacts).glob("davis-*/latest.json")):
            keys = json.loads(run.read_text()).get("keys", {})
            if "04_sfm" in keys and (run.parent / "04_sfm" / keys["04_sfm"] / "masks").is_dir():
                specs.append(f"{run.parent.name[len('davis-'):]}={a.artifacts}")
    if not specs or not Path(a.data).is_dir():
        print(f"no finished davis-* run through 04_sfm in {a.artifacts} (or no {a.data}): nothing to measure; "
              "run bench/eval_davis_e2e.py first or pass --store CLIP=STORE")
        return
    rows = []
    for spec in specs:
        clip, store = spec.split("=", 1)
        rows.append(clip_row(clip, Path(store), Path(a.data)))
        print(json.dumps(rows[-1]), flush=True)
    mean = {k: round(float(np.mean([r[k] for r in rows])), 3) for k in ("J_final", "J_instance_oracle")}
    out = ROOT / "bench" / "results" / "instance_oracle.json"
    table = [{"stage": "04_sfm", "backend": "final masks / instance oracle", "case": f"davis/{r['clip']}",
              "seconds": None, "peak_mb": None, "metric": "J final (oracle)", "value": r["J_final"],
              "notes": f"instance oracle {r['J_instance_oracle']}"} for r in rows]
    out.write_text(json.dumps({"date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="minutes"),
                               "mean": mean, "rows": rows, "table_rows": table}, indent=1) + "\n")
    print(f"mean {mean}; wrote {out}")


if __name__ == "__main__":
    main()
