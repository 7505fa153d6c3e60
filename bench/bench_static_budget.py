"""Stage 05's time to quality (issue 20): held-out PSNR against training wall time on the
40-frame synth courtyard (256x144), today's 1500 fixed steps against a budget that follows
the scene (coarse-to-fine start, steps per frame, early stop on the held-out PSNR).

    .venv/bin/python bench/bench_static_budget.py --tag after [--set coarse_fraction=0.3 ...]
    PYTHONPATH=/path/to/old/checkout/lib .venv/bin/python bench/bench_static_budget.py \
        --repo /path/to/old/checkout --tag before      # the same scene through older code

Inputs are exact (no estimation noise): the synth scene's GT cameras and GT-depth points as
04_sfm, its GT dynamic masks as the masks, so only stage 05 differs between runs. The stage
runs through its own stage.py (from --repo) with the cpu-profile defaults plus --set, one
thread. Results are kept per --tag in bench/results/static_budget.json, with the held-out
PSNR curve against training wall time. Timings are of a shared 2-core machine: noisy, so
compare tags measured back to back (the JSON records the load average).
"""
from __future__ import annotations

import argparse
import datetime as dt
import importlib.util
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "results" / "static_budget.json"


def _oracle():
    try:
        from dshgs.synth import oracle
    except ImportError:  # code from before the house move
        from dshgs.train import ground_truth as oracle
    return oracle


def _value(v: str):
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(v.lower(), v)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repo", default=str(ROOT), help="checkout whose stages/05_static/stage.py runs")
    ap.add_argument("--tag", default="current")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--set", nargs="*", default=[], help="05_static params key=value")
    a = ap.parse_args()
    import torch

    from dshgs.stage import Context
    from dshgs.synth import generate

    torch.set_num_threads(1)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    log = logging.getLogger("bench_static_budget")
    spec = importlib.util.spec_from_file_location("stage05", Path(a.repo) / "stages" / "05_static" / "stage.py")
    stage = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(stage)
    params = dict(stage.PARAMS)
    params.update({k: _value(v) for k, v in (s.split("=", 1) for s in a.set)})
    params.update(checkpoint_every=0)
    o = _oracle()
    with tempfile.TemporaryDirectory(prefix="dshgs-bench-05-") as tmp:
        root = Path(tmp)
        scene = generate("courtyard", root / "scene", frames=a.frames, size=(256, 144), seed=0, progress=False)
        inputs = {"source": o.source_from_scene(scene, root / "source"),
                  "03_classify": o.masks_from_scene(scene, root / "03_classify"),
                  "04_sfm": o.sfm_from_scene(scene, root / "04_sfm", n_points=4000, seed=0)}
        out = root / "05_static"
        out.mkdir()
        ctx = Context(out=out, inputs={k: inputs[k] for k in stage.INPUTS if k in inputs}, params=params, log=log,
                      show_progress=False)
        t = time.perf_counter()
        counts = stage.run(ctx)
        stage_s = time.perf_counter() - t
        m = json.loads((out / "metrics.json").read_text())
        c = json.loads((out / "curves.json").read_text())
    row = {"date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
           "load_avg": round(os.getloadavg()[0], 1), "repo": str(a.repo), "set": a.set,
           "heldout_psnr": m["holdout"]["psnr"], "train_psnr": m["train"]["psnr"], "steps": m["steps"],
           "planned_steps": m.get("planned_steps"), "stopped_early_at": m.get("stopped_early_at"),
           "gaussians": m["gaussians"], "train_wall_seconds": m["train_wall_seconds"],
           "stage_seconds": round(stage_s, 1), "ms_per_step": m.get("ms_per_step"),
           "curve": {"step": c.get("eval_step"), "wall": c.get("eval_wall"), "heldout_psnr": c.get("eval_psnr")},
           "counts": counts}
    res = json.loads(OUT.read_text()) if OUT.is_file() else {"runs": {}}
    res["runs"][a.tag] = row
    res["what"] = ("05_static on dshgs synth courtyard, 40 frames 256x144, GT cameras / GT-depth points / GT masks, "
                   "cpu-profile defaults plus the run's --set, 1 thread")
    res["table_rows"] = [{"stage": "05_static", "backend": f"budget ({tag})", "case": "courtyard 40 frames 256x144",
                          "seconds": r["train_wall_seconds"], "metric": "heldout_psnr", "value": r["heldout_psnr"],
                          "notes": f"{r['steps']} steps, {' '.join(r['set']) or 'defaults'}, load {r['load_avg']}",
                          "device": "cpu"} for tag, r in res["runs"].items()]
    OUT.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps({k: row[k] for k in ("heldout_psnr", "steps", "train_wall_seconds", "stage_seconds")}))


if __name__ == "__main__":
    sys.exit(main())
