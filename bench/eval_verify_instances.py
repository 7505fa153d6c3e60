"""Issue 18: stage 04's multi-view verification measured apart from stage 01's instances.

    .venv/bin/python bench/eval_verify_instances.py [--scenes street,still,...]

Each `dshgs synth` hard case runs through 01 (classical masks, or the scene's own object ids:
what a perfect instance segmenter such as SAM2 would give), 02 (dense chained matches), 03
(the two-view first pass) and 04's verification with the scene's exact cameras and static
depth (tests/motion_scene.py, the harness of tests/suites/test_motion_*.py). Per scene and
instance source: J of the two-view and the verified masks, fp (share of the frame called
dynamic outside the ground truth), the regions found dynamic and the test that decided each,
and the instance oracle: J when every (instance, frame) that is mostly inside the ground
truth is called dynamic, the best any per-instance verdict could reach with those instances.
Results: bench/results/verify_instances.json.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from dshgs.eval.metrics import instance_oracle  # noqa: E402
from motion_scene import MotionRun, run_scene  # noqa: E402

SIZES = {"street": (24, (320, 180))}   # the street test's clip; the others as the motion tests
DEFAULT = (40, (384, 216))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", default="street,courtyard,parallel,parallax,still,tripod")
    ap.add_argument("--instances", default="classical,objects")
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="dshgs-verify-") as tmp:
        for inst in a.instances.split(","):
            for name in a.scenes.split(","):
                frames, size = SIZES.get(name, DEFAULT)
                t0 = time.perf_counter()
                r = run_scene(Path(tmp) / f"{inst}_{name}", name, frames, size, instances=inst)
                dyn = [{"id": row["id"], "tracks": row["tracks"], "decided_by": row["decided_by"]}
                       for row in r.report.rows if row["verdict"] == "dynamic"]
                rows.append({"scene": name, "instances": inst, "frames": frames, "size": f"{size[0]}x{size[1]}",
                             "J_two_view": round(r.J(r.first, r.gt), 3), "J_verified": round(r.J(r.verified, r.gt), 3),
                             "fp_verified": round(r.fp(r.verified, r.gt), 4),
                             "J_instance_oracle": round(MotionRun.J([instance_oracle(i, g) for i, g in zip(r.ids, r.gt)],
                                                                    r.gt), 3),
                             "dynamic_regions": dyn,
                             "tracks_failing": r.report.counts.get("tracks_failing"),
                             "seconds": round(time.perf_counter() - t0, 1)})
                print(json.dumps(rows[-1]), flush=True)
    out = ROOT / "bench" / "results" / "verify_instances.json"
    table = [{"stage": "04_sfm", "backend": f"verify ({r['instances']} instances)",
              "case": f"synth {r['scene']} {r['size']}, {r['frames']} frames", "seconds": r["seconds"], "peak_mb": None,
              "metric": "J verified", "value": r["J_verified"],
              "notes": f"two-view J {r['J_two_view']}, fp {100 * r['fp_verified']:.2f} %, instance oracle "
                       f"{r['J_instance_oracle']}; exact cameras; seconds include 01-03"} for r in rows]
    out.write_text(json.dumps({"date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="minutes"),
                               "note": "exact cameras and static depth; 'objects' = the scene's own object ids as "
                                       "stage 01's instances", "rows": rows, "table_rows": table}, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
