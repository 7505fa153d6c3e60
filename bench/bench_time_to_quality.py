"""Time to quality of stages 05 and 06 (issue 44): held-out PSNR (05) and dynamic-pixel
PSNR (06) against training wall time, per scene, for today's defaults and each candidate.

    # the inputs, once per scene (synth: exact GT inputs; DAVIS: 01-04 of this checkout)
    .venv/bin/python bench/bench_time_to_quality.py prep --scene courtyard --scene davis-car-shadow
    # a run: stage 05 (or 06) of a checkout (--repo, its lib first on PYTHONPATH) under a tag
    PYTHONPATH=/old/lib .venv/bin/python bench/bench_time_to_quality.py run --stage 05 \
        --scene courtyard --repo /old --tag today
    .venv/bin/python bench/bench_time_to_quality.py run --stage 05 --scene courtyard --tag budget \
        [--set early_stop_patience=3 ...]
    .venv/bin/python bench/bench_time_to_quality.py summary     # ratios + bench/results/time_to_quality.png

Scenes: `courtyard` and `still` (dshgs synth, 40 frames at 384x216; 04's part from the ground
truth: GT cameras, GT-depth points, GT masks, so that only the trained stage differs) and
`davis-<clip>` (../shared/data/davis/<clip> through 01-04 with the cpu profile, once; every run
of 05/06 reads the same upstream folders). 06 runs on the `today` 05 of its scene (or the 05
run --static-tag names), so a 06 candidate on today's 05 differs from today's 06 only in 06.

A run's stage goes through its checkout's own `stages/NN/stage.py` with that checkout's
defaults plus --set, on the threads given by --threads (the JSON records them and the load
average). "Reaches today's PSNR in t" (05): today's held-out PSNR is metrics.json's (each held-out
camera fitted to the final model); a candidate reaches it at the first point of its held-out
curve (every `eval_every` steps, training wall only) at or above it, when its curve places
the held-out cameras by their trained neighbours' pose deltas (within 0.05 dB of the fit);
today's code's curve renders them at 04's poses, which reads the pose drift, so for such a
run only its final value counts. 06: one point per run, its final dynamic-pixel PSNR over every frame against 06's wall).
Results: bench/results/time_to_quality.json (runs[scene][stage][tag]).
"""
from __future__ import annotations

import argparse
import datetime as dt
import fcntl
import importlib.util
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "results" / "time_to_quality.json"
PLOT = ROOT / "bench" / "results" / "time_to_quality.png"
PREP = Path(os.environ.get("DSHGS_TTQ_STORE", "/tmp/dshgs-ttq"))
DATA = Path(os.environ.get("DSHGS_DATA", ROOT.parent / "shared" / "data"))
SYNTH = {"courtyard": dict(frames=40, size=(384, 216)), "still": dict(frames=40, size=(384, 216))}
STAGES = {"05": "05_static", "06": "06_dynamic"}
sys.path.insert(0, str(ROOT / "bench"))
from bench_static_budget import _value  # noqa: E402  (key=value as int, float, bool or str)


def _commit(repo: Path) -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=repo, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def prep(scene: str) -> dict:
    """The scene's upstream folders (source, 03_classify, 04_sfm), made once under PREP."""
    d = PREP / scene
    done = d / "inputs.json"
    if done.is_file():
        return json.loads(done.read_text())
    d.mkdir(parents=True, exist_ok=True)
    if scene in SYNTH:
        from dshgs.synth import generate, oracle
        s = SYNTH[scene]
        sc = generate(scene, d / "scene", frames=s["frames"], size=s["size"], seed=0, progress=False)
        inputs = {"source": str(oracle.source_from_scene(sc, d / "source")),
                  "03_classify": str(oracle.masks_from_scene(sc, d / "03_classify")),
                  "04_sfm": str(oracle.sfm_from_scene(sc, d / "04_sfm", n_points=4000, seed=0))}
    elif scene.startswith("davis-"):
        clip = scene[len("davis-"):]
        store = d / "store"
        log = d / "prep.log"
        with open(log, "w") as f:
            rc = subprocess.call([sys.executable, "-m", "dshgs.cli", "run", str(DATA / "davis" / clip),
                                  "--name", clip, "--profile", "cpu", "--artifacts", str(store),
                                  "--until", "04_sfm", "--no-progress"], stdout=f, stderr=subprocess.STDOUT)
        if rc != 0:
            raise SystemExit(f"prep {scene}: dshgs run failed (see {log})")
        from eval_davis_e2e import _run_keys
        keys = _run_keys(log)
        folder = {"source": "00_source"}  # the store's folder of each stage
        inputs = {k: str(store / clip / folder.get(k, k) / keys[k]) for k in ("source", "03_classify", "04_sfm")}
    else:
        raise SystemExit(f"unknown scene {scene!r}: courtyard, still or davis-<clip>")
    done.write_text(json.dumps(inputs, indent=1))
    return inputs


def _stage_module(repo: Path, stage: str):
    spec = importlib.util.spec_from_file_location(f"ttq_{stage}", repo / "stages" / stage / "stage.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _psnr_of_dynamic(out: Path) -> float | None:
    m = json.loads((out / "metrics.json").read_text())
    return m.get("psnr_dynamic")


def run(a) -> dict:
    import torch

    from dshgs.stage import Context

    torch.set_num_threads(a.threads)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    log = logging.getLogger("ttq")
    stage = STAGES[a.stage]
    repo = Path(a.repo).resolve()
    mod = _stage_module(repo, stage)
    params = dict(mod.PARAMS)
    params.update({k: _value(v) for k, v in (s.split("=", 1) for s in a.set)})
    params.update(checkpoint_every=0)
    if "threads" in params:
        params["threads"] = a.threads
    inputs = prep(a.scene)
    out = PREP / a.scene / f"{stage}-{a.tag}"
    if out.exists():
        subprocess.call(["rm", "-rf", str(out)])
    out.mkdir(parents=True)
    if stage == "06_dynamic":
        base = PREP / a.scene / f"05_static-{a.static_tag}"
        if not (base / "metrics.json").is_file():
            raise SystemExit(f"06 on {a.scene} needs 05 {a.static_tag!r} first (run --stage 05 --tag "
                             f"{a.static_tag})")
        inputs = {**inputs, "05_static": str(base)}
    ctx = Context(out=out, inputs={k: Path(inputs[k]) for k in mod.INPUTS if k in inputs}, params=params, log=log,
                  show_progress=False)
    t = time.perf_counter()
    counts = mod.run(ctx)
    stage_s = time.perf_counter() - t
    m = json.loads((out / "metrics.json").read_text())
    row = {"date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
           "commit": _commit(repo), "set": a.set, "threads": a.threads,
           **({"static_tag": a.static_tag} if stage == "06_dynamic" else {}),
           "load_avg": round(os.getloadavg()[0], 2), "stage_seconds": round(stage_s, 1), "counts": counts}
    if stage == "05_static":
        c = json.loads((out / "curves.json").read_text())
        # how the curve places a held-out camera: at 04's pose, or moved by its trained
        # neighbours' pose deltas (static/train.py neighbour_deltas; within 0.05 dB of the fit
        # that metrics.json's held-out PSNR makes)
        src = (repo / "lib" / "dshgs" / "static" / "train.py").read_text()
        row["curve_protocol"] = "neighbour deltas" if "def neighbour_deltas" in src else "04 pose"
        row.update({"heldout_psnr": m["holdout"]["psnr"], "train_psnr": m["train"]["psnr"],
                    "steps": m["steps"], "planned_steps": m.get("planned_steps"),
                    "stopped_early_at": m.get("stopped_early_at"), "gaussians": m["gaussians"],
                    "train_wall_seconds": m["train_wall_seconds"], "ms_per_step": m.get("ms_per_step"),
                    "curve": {"step": c.get("eval_step"), "wall": c.get("eval_wall"),
                              "psnr": c.get("eval_psnr"), "gaussians": c.get("eval_gaussians")}})
    else:
        row.update({"psnr_dynamic": m.get("psnr_dynamic"), "psnr": m.get("psnr"),
                    "psnr_static": m.get("psnr_static"),
                    "worst_frame": min([p for p in (m.get("per_frame") or {}).get("psnr", []) if p is not None],
                                       default=None),
                    "dynamic_gaussians": m.get("dynamic_gaussians"), "steps": m.get("steps"),
                    "train_wall_seconds": m.get("train_seconds", stage_s)})
    with open(OUT.with_suffix(".lock"), "w") as lock:  # runs of several scenes may end at once
        fcntl.flock(lock, fcntl.LOCK_EX)
        res = json.loads(OUT.read_text()) if OUT.is_file() else {"runs": {}}
        res["runs"].setdefault(a.scene, {}).setdefault(a.stage, {})[a.tag] = row
        OUT.write_text(json.dumps(res, indent=1) + "\n")
    keys = ("heldout_psnr", "psnr_dynamic", "gaussians", "dynamic_gaussians", "steps", "train_wall_seconds",
            "stage_seconds")
    print(json.dumps({k: row[k] for k in keys if k in row}))
    return row


def reach_time(row: dict, target: float) -> float | None:
    """Training wall (s) at which a 05 run's held-out curve first reaches `target`."""
    c = row.get("curve") or {}
    for w, p in zip(c.get("wall") or [], c.get("psnr") or []):
        if p is not None and p >= target - 1e-9:
            return w
    return None


def summary(_a=None) -> dict:
    with open(OUT.with_suffix(".lock"), "w") as lock:  # a run may be writing its row
        fcntl.flock(lock, fcntl.LOCK_EX)
        return _summary()


def _summary() -> dict:
    res = json.loads(OUT.read_text())
    table, rows = {}, []
    for scene, stages in res["runs"].items():
        for st, runs in stages.items():
            today = runs.get("today")
            if today is None:
                continue
            for tag, r in runs.items():
                if st == "05":
                    # today's held-out PSNR as metrics.json gives it (each held-out camera fitted
                    # to the model: the same in every code version); a curve that places the
                    # held-out cameras by their neighbours' deltas reads the same quantity at
                    # every evaluation, one at 04's poses does not (then only the final counts)
                    target, t0 = today["heldout_psnr"], today["train_wall_seconds"]
                    if r.get("curve_protocol") == "neighbour deltas":
                        t = reach_time(r, target)
                    else:
                        t = r["train_wall_seconds"] if r["heldout_psnr"] >= target - 1e-9 else None
                    final, val = r["heldout_psnr"], "heldout_psnr"
                    n = r["gaussians"]
                else:
                    target, t0 = today["psnr_dynamic"], today["stage_seconds"]
                    ok = r["psnr_dynamic"] is not None and r["psnr_dynamic"] >= target - 1e-9
                    t = r["stage_seconds"] if ok else None
                    final, val = r["psnr_dynamic"], "dynamic_psnr"
                    n = r["dynamic_gaussians"]
                own = r["train_wall_seconds"] if st == "05" else r["stage_seconds"]
                table.setdefault(scene, {}).setdefault(st, {})[tag] = {
                    "final": final, "seconds": own, "gaussians": n,
                    "reaches_today_at_s": t, "today": target,
                    "heldout_psnr_metrics": r.get("heldout_psnr"), "ratio_to_today": None if t is None else round(t / t0, 3)}
                rows.append({"stage": STAGES[st], "backend": tag, "case": scene, "seconds": own,
                             "metric": val, "value": final,
                             "notes": (f"reaches today's {target:.2f} at {t:.0f} s ({t / t0:.2f} x)" if t is not None
                                       else f"never reaches today's {target:.2f}") + f"; {n} Gaussians",
                             "device": "cpu"})
    res["summary"] = table
    res["table_rows"] = rows
    OUT.write_text(json.dumps(res, indent=1) + "\n")
    _plot(res)
    print(json.dumps(table, indent=1))
    return table


def _plot(res: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = [s for s in res["runs"] if "05" in res["runs"][s] or "06" in res["runs"][s]]
    fig, axes = plt.subplots(2, max(len(scenes), 1), figsize=(4 * max(len(scenes), 1), 7), squeeze=False)
    for j, scene in enumerate(scenes):
        ax = axes[0, j]
        runs05 = res["runs"][scene].get("05") or {}
        for tag, r in runs05.items():
            c = r.get("curve") or {}
            if c.get("wall"):
                old = r.get("curve_protocol") != "neighbour deltas"  # held-out at 04's poses
                ax.plot(c["wall"], c["psnr"], ls="--" if old else "-", lw=2.0 if tag == "today" else 1.2,
                        label=f"{tag} ({r['gaussians'] // 1000}k){' at 04 poses' if old else ''}")
                ax.plot([r["train_wall_seconds"]], [r["heldout_psnr"]], "o", ms=4,
                        color=ax.lines[-1].get_color())
        if "today" in runs05:
            ax.axhline(runs05["today"]["heldout_psnr"], color="k", lw=0.6, ls=":")
            ax.axvline(runs05["today"]["train_wall_seconds"] / 3, color="k", lw=0.6, ls=":")
        ax.set_title(f"05 {scene} (dots: metrics.json; dotted: today's, 1/3 its time)", fontsize=8)
        ax.set_xlabel("training wall (s)")
        ax.set_ylabel("held-out PSNR (dB)")
        ax.grid(alpha=.3)
        ax.legend(fontsize=7)
        ax = axes[1, j]
        for tag, r in (res["runs"][scene].get("06") or {}).items():
            if r.get("psnr_dynamic") is not None:
                ax.scatter([r["stage_seconds"]], [r["psnr_dynamic"]], label=tag, s=30 if tag == "today" else 15)
        ax.set_title(f"06 {scene}")
        ax.set_xlabel("06 wall (s)")
        ax.set_ylabel("dynamic-pixel PSNR (dB)")
        ax.grid(alpha=.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(PLOT, dpi=90)


def main() -> None:
    ap = argparse.ArgumentParser()
    # no command (as `make bench` runs it): the summary of the runs recorded so far; a sweep
    # takes an hour or more of one core and a worktree of the code to compare against
    sub = ap.add_subparsers(dest="cmd")
    p = sub.add_parser("prep")
    p.add_argument("--scene", action="append", required=True)
    r = sub.add_parser("run")
    r.add_argument("--stage", choices=sorted(STAGES), required=True)
    r.add_argument("--scene", required=True)
    r.add_argument("--tag", required=True)
    r.add_argument("--repo", default=str(ROOT), help="checkout whose stages/NN/stage.py runs (its lib first "
                                                     "on PYTHONPATH)")
    r.add_argument("--set", nargs="*", default=[], help="params of the stage, key=value")
    r.add_argument("--static-tag", default="today", help="06: the 05 run (tag) whose model it freezes")
    r.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "2")))
    sub.add_parser("summary")
    a = ap.parse_args()
    if a.cmd == "prep":
        for s in a.scene:
            print(s, prep(s))
    elif a.cmd == "run":
        run(a)
    elif OUT.is_file():
        summary()
    else:
        print(f"no runs yet ({OUT}); see this script's docstring for prep / run / summary")


if __name__ == "__main__":
    sys.exit(main())
