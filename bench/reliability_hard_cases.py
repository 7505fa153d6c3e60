"""The numerical hard cases of tests/suites/test_hard_cases.py at a size where every stage has a
chance (default: 24 frames of 256x144, the demo's size), each through the whole pipeline
in-process: did it complete, where and why did it stop, is every number finite, and what
did the logs say was degenerate.

    python bench/reliability_hard_cases.py [--frames 24] [--size 256x144] [--cases still,tripod]

Writes bench/results/reliability_hard_cases.json.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
SHORT_TRAINING = ("static.iterations=100", "static.densify_start=20", "static.densify_every=20",
                  "static.eval_every=50", "dynamic.iterations=60", "dynamic.refine_start=10",
                  "dynamic.refine_every=10", "dynamic.refine_stop=50")

# log lines worth quoting: what a stage decided about a degenerate input
NOTEWORTHY = re.compile(r"degenerate|fixed|does not move|no dynamic|nothing|fewer than|unknown|only \d+|"
                        r"dynamic of|blank|registered|warning", re.I)


def table_rows(out: dict) -> list[dict]:
    """bench/README.md's table rows: one per case."""
    rows = []
    for case, r in out["cases"].items():
        rows.append({"stage": "pipeline", "backend": "hard case", "case": f"{case} {out['size']} x{out['frames']}",
                     "seconds": r["seconds"], "metric": "non-finite values", "value": len(r["nonfinite"]),
                     "notes": "completed" if r["completed"] else f"stopped in {r['stopped_in']} (one-line error)"
                     if not r["unexpected_exception"] else f"CRASHED in {r['stopped_in']}"})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--size", default="256x144")
    ap.add_argument("--cases", default="textureless,fast_object,half_frame,still,tripod,motion_blur")
    ap.add_argument("--set", dest="sets", action="append", default=None,
                    help="params for every case (default: SHORT_TRAINING, 100 + 60 iterations)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "reliability_hard_cases.json"))
    args = ap.parse_args()

    import torch

    from dshgs.errors import DshgsError
    from dshgs.pipeline import Store, execute, load_pipeline, plan
    from reliability_helpers import check_store, nonfinite
    from test_hard_cases import write_scene

    torch.set_num_threads(2)
    w, h = (int(v) for v in args.size.split("x"))
    pipe = load_pipeline(ROOT / "pipeline.yaml")
    sets = args.sets if args.sets is not None else [
        s for s in SHORT_TRAINING if s.split(".")[0] in {spec.short for spec in pipe.stages.values()}]
    results = {}
    with tempfile.TemporaryDirectory(prefix="dshgs-hard-") as tmp:
        for case in args.cases.split(","):
            t0 = time.time()
            root = Path(tmp) / case
            facts = write_scene(case, root / "scene", frames=args.frames, size=(w, h))
            store = Store(root / "art")
            p, src = plan(pipe, str(root / "scene"), store, name=case, sets=sets)
            error = None
            try:
                execute(p, src, store, progress=False)
            except DshgsError as e:
                error = str(e)
            notes = {}
            for log in sorted((root / "art" / case).glob("*/*/log.txt")) + \
                    sorted((root / "art" / case).glob("*/.work-*/log.txt")):
                lines = [ln.split(" ", 3)[-1] for ln in log.read_text().splitlines() if NOTEWORTHY.search(ln)]
                if lines:
                    notes[log.parent.parent.name] = lines[:6]
            results[case] = {
                "completed": error is None,
                "stopped_in": next((s.name for s in p.steps if not s.cached), None) if error else None,
                "error": error, "unexpected_exception": bool(error and " failed: " in error),
                "nonfinite": nonfinite(root / "art"), "store_problems": check_store(root / "art"),
                "gt_dynamic_fraction_max": round(max(facts["dynamic_fraction"]), 3),
                "degenerate_notes": notes, "seconds": round(time.time() - t0, 1)}
            print(f"{case}: {'completed' if error is None else 'stopped: ' + error} ({results[case]['seconds']} s)")
    out = {"command": "python bench/reliability_hard_cases.py " + " ".join(sys.argv[1:]),
           "frames": args.frames, "size": args.size, "sets": sets, "cases": results,
           "completed": sum(r["completed"] for r in results.values()),
           "unexpected_exceptions": sum(r["unexpected_exception"] for r in results.values()),
           "nonfinite_files": sum(len(r["nonfinite"]) for r in results.values())}
    out["table_rows"] = table_rows(out)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
