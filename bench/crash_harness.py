"""Crash at any moment: SIGKILL `dshgs run` at many points, re-run, compare with an
uninterrupted run.

    python bench/crash_harness.py                       # tripod 96x54, 8 frames, 30 kills (~20 min)
    python bench/crash_harness.py --scene courtyard --size 256x144 --frames 24 --kills 40
    python bench/crash_harness.py --compare-only --work DIR   # redo the comparison of a finished run

What it does, on a small synthetic scene and the real pipeline.yaml:
  1. an uninterrupted reference run (in child mode "count", which records how many
     os.replace calls, i.e. atomic writes and renames, each stage makes and how long it
     runs), then a second uninterrupted run in another store: which stages are bitwise
     reproducible at all;
  2. a chain of runs in a third store, each SIGKILLed at one kill point, spread over every
     stage that ran: the n-th atomic rename of a stage (just before it, or just after),
     a time inside the stage (also inside C++: pycolmap, OpenCV), a kill from outside
     (the parent sends SIGKILL a while after the stage's "running" log line);
  3. after every kill: `check_store` (no folder under a key name without a manifest whose
     every sha256 matches, no torn latest.json) and "nothing lost" (every artifact that was
     complete before the kill is still there, untouched);
  4. a final run without kills, then per stage: same cache keys and sha256 of every file as
     the reference (bitwise), except stages the second reference run showed are not
     reproducible, compared within a tolerance; and `dshgs export` of both compared file by
     file (bitwise for the data items; summary/report/videos hold timings).
Writes bench/results/reliability.json.

Child mode (used here and by tests/suites/test_crash_harness.py): installs the kill hooks in this
process, then runs the CLI:
    python bench/crash_harness.py --child '{"stage": "01_sam2", "event": "replace", "n": 3,
                                            "when": "before"}' -- run SOURCE --artifacts DIR ...
Events: "replace" (the n-th os.replace of the stage, when "before" or "after" it runs; n<0
counts from the stage's last), "manifest" / "rename" (the os.replace that puts the
manifest in place / renames the work folder into place, before or after it), "time"
(`seconds` after the stage starts), "latest" (the `nth` rename of latest.json, which
`execute` writes when it starts and when it ends), "count" (no kill; write per-stage counts
to spec["record"]), "none". Stage "end" is the work outside any stage.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = "manifest.json"
BENCH_TIMEOUT_S = 3600  # bench/run_all.py: about 20 minutes on a busy 2-core machine
# training short enough for 30 kills, long enough to checkpoint (05) and densify (05, 06)
TINY_TRAINING = ("static.iterations=30", "static.checkpoint_every=10", "static.densify_start=10",
                 "static.densify_every=10", "static.eval_every=10", "static.max_gaussians=3000",
                 "dynamic.iterations=20", "dynamic.refine_start=5", "dynamic.refine_every=5",
                 "dynamic.refine_stop=15", "dynamic.max_gaussians=2000")


# --------------------------------------------------------------------------- invariants

def complete_artifacts(root: Path) -> dict[tuple[str, str, str], dict | None]:
    """Every folder under a key name: {(dataset, stage folder, key): manifest or None}."""
    out: dict = {}
    root = Path(root)
    if not root.is_dir():
        return out
    for ds in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        for stage in sorted(p for p in ds.iterdir() if p.is_dir() and not p.name.startswith(".")):
            for art in sorted(p for p in stage.iterdir() if not p.name.startswith(".")):
                try:
                    man = json.loads((art / MANIFEST).read_text())
                except (OSError, ValueError):
                    man = None
                out[(ds.name, stage.name, art.name)] = man
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(1 << 20):
            h.update(b)
    return h.hexdigest()


def check_store(root: Path) -> list[str]:
    """Problems of an artifact store that a crash must never cause ([] = sound):
    a folder under a key name without a readable manifest naming that key, a file of it
    missing/changed/unlisted, a torn latest.json or digest cache."""
    root = Path(root)
    problems = []
    for (ds, stage, key), man in complete_artifacts(root).items():
        art = root / ds / stage / key
        where = f"{ds}/{stage}/{key}"
        if not art.is_dir():
            problems.append(f"{where}: a file under a key name")
            continue
        if man is None:
            problems.append(f"{where}: no valid {MANIFEST}")
            continue
        if man.get("key") != key:
            problems.append(f"{where}: manifest names key {man.get('key')!r}")
        files = man.get("files", {})
        for rel, info in files.items():
            p = art / rel
            if not p.is_file():
                problems.append(f"{where}/{rel}: missing")
            elif p.stat().st_size != info["size"] or _sha256(p) != info["sha256"]:
                problems.append(f"{where}/{rel}: differs from its manifest")
        present = {p.relative_to(art).as_posix() for p in art.rglob("*") if p.is_file()}
        extra = sorted(present - set(files) - {MANIFEST})
        if extra:
            problems.append(f"{where}: files not in the manifest: {extra[:3]}")
    for f in [root / ".digests.json", *root.glob("*/latest.json")]:
        if f.exists():
            try:
                json.loads(f.read_text())
            except ValueError:
                problems.append(f"{f.relative_to(root)}: torn JSON")
    return problems


def nothing_lost(before: dict, after: dict) -> list[str]:
    """Artifacts complete in `before` must still be complete and untouched (same manifest)."""
    lost = []
    for k, man in before.items():
        if man is None:
            continue
        if k not in after:
            lost.append(f"{'/'.join(k)} disappeared")
        elif after[k] != man:
            lost.append(f"{'/'.join(k)} was rewritten (finished {man.get('finished')} -> "
                        f"{(after[k] or {}).get('finished')})")
    return lost


# --------------------------------------------------------------------------- child mode

def child(spec: dict, argv: list[str]) -> int:
    """Install the kill hooks described by `spec`, then run the CLI with `argv`."""
    from dshgs.cli import main
    from dshgs.pipeline import runner

    state = {"stage": "end", "n": 0, "t0": time.time()}  # "end": outside any stage
    counts: dict[str, dict] = {}

    def die() -> None:
        os.kill(os.getpid(), signal.SIGKILL)

    def timed_die() -> None:
        if state["stage"] == spec.get("stage"):
            print("crash_harness: timer fired", file=sys.stderr, flush=True)
            die()

    def targeted() -> bool:
        return spec.get("stage") == state["stage"]

    def enter(stage: str) -> None:
        if state["stage"] != "end":
            counts.setdefault(state["stage"], {})["seconds"] = time.time() - state["t0"]
        state.update(stage=stage, n=0, t0=time.time())
        counts.setdefault(stage, {"replace": 0})
        if targeted() and spec["event"] == "time" and stage != "end":
            t = threading.Timer(float(spec["seconds"]), timed_die)
            t.daemon = True
            t.start()

    real_run_step = runner._run_step

    def run_step(p, s, *a, **kw):
        enter(s.name)
        try:
            return real_run_step(p, s, *a, **kw)
        finally:
            enter("end")

    runner._run_step = run_step
    real_replace = os.replace
    total = spec.get("total")  # replaces of the targeted stage in the reference (for n < 0)

    def replace(src, dst, *a, **kw):
        st = state["stage"]
        state["n"] += 1
        counts.setdefault(st, {"replace": 0})["replace"] = state["n"]
        n = spec.get("n", 0)
        if n < 0 and total:
            n = total + 1 + n
        ev = spec["event"]
        if Path(dst).name == "latest.json":
            state["latest"] = state.get("latest", 0) + 1
        hit = (ev == "latest" and Path(dst).name == "latest.json" and state["latest"] == spec.get("nth", 1)) or \
            targeted() and (
            (ev == "replace" and state["n"] == n)
            # a timed kill that has not fired yet fires at the latest when the stage would complete
            or (ev in ("time", "external") and Path(src).name.startswith(".work-") and spec.get("when") == "before")
            or (ev == "rename" and Path(src).name.startswith(".work-"))  # the artifact's rename into place
            or (ev == "manifest" and Path(dst).name == MANIFEST))
        if hit and spec.get("when") == "before":
            die()
        r = real_replace(src, dst, *a, **kw)
        if hit:
            die()
        return r

    os.replace = replace
    try:
        rc = main(argv)
    finally:
        if spec["event"] == "count" and spec.get("record"):
            enter("end")
            counts["end"]["seconds"] = 0.0
            Path(spec["record"]).write_text(json.dumps(counts, indent=1))
    return rc


# --------------------------------------------------------------------------- driving runs

def run_child(spec: dict, cli_args: list[str], env: dict | None = None, timeout: float = 900,
              external: tuple[str, float] | None = None) -> dict:
    """Run the CLI in child mode with `spec`; `external=(stage, seconds)`: the parent sends
    SIGKILL `seconds` after the child logs that `stage` is running. Returns
    {"rc", "killed", "seconds", "tail"}."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(spec), "--", *cli_args]
    t0 = time.time()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                            cwd=str(ROOT))
    lines: list[str] = []
    timer = None
    fired = {"ext": False}

    def kill() -> None:
        fired["ext"] = True
        proc.send_signal(signal.SIGKILL)

    def reader() -> None:
        nonlocal timer
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))
            if external and timer is None and f"dshgs.{external[0]}: running" in line:
                timer = threading.Timer(external[1], kill)
                timer.daemon = True
                timer.start()

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    try:
        rc = proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        rc = proc.wait()
    th.join(5)
    if timer is not None:
        timer.cancel()
    timer_fired = fired["ext"] or any(line.startswith("crash_harness: timer fired") for line in lines)
    return {"rc": rc, "killed": rc == -signal.SIGKILL, "seconds": round(time.time() - t0, 2),
            "tail": "\n".join(lines[-6:]), "lines": lines, "timer_fired": timer_fired}


def stage_files(root: Path, dataset: str) -> dict[str, dict]:
    """{stage folder: {"key", "dir", "files": {rel: sha256}}} of the keys in latest.json."""
    latest = json.loads((root / dataset / "latest.json").read_text())
    out = {}
    for name, key in latest["keys"].items():
        folder = "00_source" if name == "source" else name
        d = root / dataset / folder / key
        if not (d / MANIFEST).is_file():
            continue  # not run (--until) or failed
        man = json.loads((d / MANIFEST).read_text())
        out[folder] = {"key": key, "dir": str(d),
                       "files": {r: i["sha256"] for r, i in man["files"].items() if r != "log.txt"}}
    return out


TIMING_KEYS = ("seconds", "timings_s", "timings", "wall_seconds", "elapsed", "pairs_per_second", "wall",
               "eval_wall", "train_wall")


def _strip_timings(o):
    if isinstance(o, dict):
        return {k: _strip_timings(v) for k, v in o.items()
                if not (k in TIMING_KEYS or k.endswith("_seconds") or k.endswith("_per_second"))}
    if isinstance(o, list):
        return [_strip_timings(v) for v in o]
    return o


def _colmap_summary(folder: Path) -> dict:
    """A COLMAP model by image *name* (ids are numbering only): poses, 2D points, 3D points."""
    import numpy as np
    import pycolmap

    r = pycolmap.Reconstruction(str(folder))
    images = {}
    for im in r.images.values():
        m = im.cam_from_world().matrix() if callable(im.cam_from_world) else im.cam_from_world.matrix()
        images[im.name] = (np.round(np.asarray(m), 9).tolist(), [p.xy.tolist() for p in im.points2D],
                           [p.has_point3D() for p in im.points2D], r.cameras[im.camera_id].params.tolist())
    pts = sorted(np.round(np.asarray(p.xyz), 9).tolist() for p in r.points3D.values())
    return {"images": images, "points3D": pts}


def equivalent(a: Path, b: Path) -> str | None:
    """Why two differing files mean the same (timings aside, COLMAP ids, PNG metadata), or None."""
    try:
        if a.suffix == ".json":
            if _strip_timings(json.loads(a.read_text())) == _strip_timings(json.loads(b.read_text())):
                return "equal apart from timings"
        elif a.suffix == ".bin" and (a.parent / "cameras.bin").is_file():
            if _colmap_summary(a.parent) == _colmap_summary(b.parent):
                return "the same COLMAP model, images numbered in another order"
        elif a.suffix == ".png":
            import cv2
            import numpy as np

            x, y = cv2.imread(str(a), cv2.IMREAD_UNCHANGED), cv2.imread(str(b), cv2.IMREAD_UNCHANGED)
            if x is not None and y is not None and x.shape == y.shape and np.array_equal(x, y):
                return "same pixels"
    except Exception:  # a comparison helper: unexplained means "differs", never a crash here
        return None
    return None


# Files two uninterrupted runs already disagree on (training on the CPU: float32 sums in
# thread order, then threshold decisions such as densification) must be as close to the
# reference after the crashes as a second clean run is: images at least min(40 dB, the
# clean runs' PSNR - 3 dB); arrays (PLY, NPZ, checkpoints, JSON numbers) within
# max(1e-3, 3 x the clean runs') relative L2; a different array length (Gaussian count) only
# where the clean runs differ in it too, by at most 25 %.
TOLERANCE = {"psnr_db": 40.0, "psnr_drop_db": 3.0, "rel_l2": 1e-3, "times": 3.0, "count_frac": 0.25}


def within(d: dict | None, run_to_run: dict | None) -> bool:
    """Is a crashed-vs-reference difference `d` (from _numeric_diff) as small as the
    difference between two uninterrupted runs (`run_to_run`), by TOLERANCE?"""
    if not d or "error" in d:
        return False
    r = run_to_run if isinstance(run_to_run, dict) else {}
    if "psnr_db" in d:
        floor = min(TOLERANCE["psnr_db"], r.get("psnr_db", 1e9) - TOLERANCE["psnr_drop_db"])
        return d["psnr_db"] >= floor
    if "rel_l2" in d:
        return d["rel_l2"] <= max(TOLERANCE["rel_l2"], TOLERANCE["times"] * r.get("rel_l2", 0.0))
    if "shapes" in d:  # e.g. a different Gaussian count: allowed where two clean runs differ too
        na, nb = d["shapes"][0][0], d["shapes"][1][0]
        return "shapes" in r and abs(na - nb) <= TOLERANCE["count_frac"] * max(na, 1)
    return False


def compare_stages(ref: dict, other: dict, run_to_run: dict | None = None) -> dict[str, dict]:
    """Per stage: same key; bitwise; every differing file explained by `equivalent` or, for
    a file two uninterrupted runs already disagree on ("stage/file" in `run_to_run`, with
    their difference), `within` that; "ok" when all of it holds."""
    out = {}
    for stage, a in ref.items():
        b = other.get(stage)
        if b is None:
            out[stage] = {"same_key": False, "bitwise": False, "ok": False, "differs": {"<stage>": "missing"}}
            continue
        differs = {}
        for rel in sorted(set(a["files"]) | set(b["files"])):
            if a["files"].get(rel) == b["files"].get(rel):
                continue
            if rel not in a["files"] or rel not in b["files"]:
                differs[rel] = "only in one"
                continue
            fa, fb = Path(a["dir"]) / rel, Path(b["dir"]) / rel
            why = equivalent(fa, fb)
            if why is None and run_to_run is not None and f"{stage}/{rel}" in run_to_run:
                d = _numeric_diff(fa, fb)
                if within(d, run_to_run[f"{stage}/{rel}"]):
                    why = f"within tolerance: {d} (two clean runs: {run_to_run[f'{stage}/{rel}']})"
            differs[rel] = why or "DIFFERS"
        out[stage] = {"same_key": a["key"] == b["key"], "bitwise": not differs,
                      "ok": a["key"] == b["key"] and all(v not in ("DIFFERS", "only in one") for v in differs.values()),
                      "differs": differs}
    return out


# Export items that hold timings or encoder metadata: not compared bitwise.
EXPORT_NOT_COMPARED = ("summary.json", "report.html", "videos/")


def compare_exports(a: Path, b: Path, tolerance: dict | None = None) -> dict:
    """File by file: counts of "equal" (bytes) and "skipped" (timings), and {rel: why} for
    "equivalent" (see `equivalent`), "close" (`within` the run-to-run difference that
    `tolerance` {rel: diff} gives for the file) and "differs"."""
    files_a = {p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file()}
    files_b = {p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file()}
    res: dict = {"equal": 0, "skipped": 0, "equivalent": {}, "close": {}, "differs": {}}
    for rel in sorted(files_a | files_b):
        if rel.startswith(EXPORT_NOT_COMPARED):
            res["skipped"] += 1
            continue
        if rel not in files_a or rel not in files_b:
            res["differs"][rel] = "only in one export"
            continue
        if _sha256(a / rel) == _sha256(b / rel):
            res["equal"] += 1
            continue
        why = equivalent(a / rel, b / rel)
        if why:
            res["equivalent"][rel] = why
            continue
        detail = _numeric_diff(a / rel, b / rel)
        ok = tolerance is not None and rel in tolerance and within(detail, tolerance[rel])
        (res["close"] if ok else res["differs"])[rel] = detail or "bytes differ"
    return res


def _numeric_diff(a: Path, b: Path) -> dict | None:
    import numpy as np

    try:
        if a.suffix == ".png":
            import cv2

            x = cv2.imread(str(a), cv2.IMREAD_UNCHANGED).astype(np.float64) / 255.0
            y = cv2.imread(str(b), cv2.IMREAD_UNCHANGED).astype(np.float64) / 255.0
            if x.shape != y.shape:
                return {"shape": [list(x.shape), list(y.shape)]}
            mse = float(np.mean((x - y) ** 2))
            return {"psnr_db": 99.0 if mse == 0 else float(-10 * np.log10(mse)),
                    "max_abs": float(np.abs(x - y).max())}
        if a.suffix in (".npz", ".ply", ".pt", ".json"):
            xa, xb = _arrays(a), _arrays(b)
            if set(xa) != set(xb):
                return {"fields": sorted(set(xa) ^ set(xb))[:5]}
            worst, where = 0.0, None
            for k in xa:
                u, v = xa[k], xb[k]
                if u.shape != v.shape:
                    return {"shape_of": k, "shapes": [list(u.shape), list(v.shape)]}
                d = float(np.linalg.norm(u - v) / max(np.linalg.norm(u), 1e-12))
                if d > worst:
                    worst, where = d, k
            return {"rel_l2": worst, "worst": where}
    except Exception as e:  # a comparison helper: report, do not crash the harness
        return {"error": f"{type(e).__name__}: {e}"}
    return None


def _arrays(path: Path) -> dict:
    """Every numeric array of an NPZ / PLY (per vertex property) / torch checkpoint / JSON
    (per path to a number list or number), float64."""
    import numpy as np

    out: dict = {}

    def walk(name, o):
        if hasattr(o, "detach"):  # a torch tensor
            o = o.detach().cpu().numpy()
        if isinstance(o, np.ndarray) and o.dtype.kind in "fiub":
            out[name] = o.astype(np.float64)
        elif isinstance(o, bool) or o is None or isinstance(o, str):
            return
        elif isinstance(o, (int, float)):
            out[name] = np.array([float(o)])
        elif isinstance(o, dict):
            for k, v in o.items():
                if not (k in TIMING_KEYS or str(k).endswith(("_seconds", "_per_second"))):
                    walk(f"{name}.{k}", v)
        elif isinstance(o, (list, tuple)):
            if o and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in o):
                out[name] = np.asarray(o, np.float64)
            else:
                for i, v in enumerate(o):
                    walk(f"{name}[{i}]", v)

    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            for k in z.files:
                walk(k, z[k])
    elif path.suffix == ".ply":
        sys.path.insert(0, str(ROOT / "tests"))
        from reliability_helpers import _ply_vertices

        v = _ply_vertices(path)
        for f in v.dtype.names:
            walk(f, np.asarray(v[f]))
    elif path.suffix == ".pt":
        import torch

        walk("", torch.load(path, map_location="cpu", weights_only=True))
    elif path.suffix == ".json":
        walk("", json.loads(path.read_text()))
    return out


def plan_kills(counts: dict, order: list[str], n_kills: int, external_every: int = 4) -> list[dict]:
    """Kill specs spread over every stage in `order` (pipeline order; "end" = writing
    latest.json after the last stage), about in proportion to each stage's atomic renames
    and seconds. Every stage gets, last in its group and in this order: a kill just before
    the rename of its work folder into place (manifest written, folder not renamed) and one
    just after it (renamed, digest cache not saved); the others are spread over the stage:
    a time inside it, the n-th atomic rename (a torn write), or a SIGKILL from outside.
    Only the very last kill of a stage lets it complete, so every kill point is reached."""
    stages = [s for s in order if s in counts]
    weight = {s: 1.0 + counts[s].get("replace", 0) ** 0.5 + 2 * counts[s].get("seconds", 0.0) ** 0.5
              for s in stages}
    per = {s: 3 for s in stages}  # "end": its 3 fixed points; a stage: one inside it + the 2 at its rename
    while sum(per.values()) < n_kills:
        s = max((s for s in stages if s != "end"), key=lambda s: weight[s] / per[s])
        per[s] += 1
    specs: list[dict] = []
    k = 0
    for s in stages:
        R = counts[s].get("replace", 0)
        secs = counts[s].get("seconds", 0.0)
        if s == "end":  # latest.json, written when the run starts and when it ends
            specs += [{"stage": s, "event": "latest", "nth": 1, "when": "before"},
                      {"stage": s, "event": "latest", "nth": 2, "when": "before"},
                      {"stage": s, "event": "latest", "nth": 2, "when": "after"}]
            continue
        # renames before the manifest's: frames, masks, JSON files written atomically by the stage
        rename = max(1, R - 2)
        spread = per[s] - 2
        for i in range(spread):
            k += 1
            frac = (i + 1) / (spread + 1)
            if k % external_every == 0 and secs > 1.0:
                specs.append({"stage": s, "event": "external", "seconds": round(frac * secs * 0.5, 3)})
            elif i % 2 == 0 and secs > 0.3:
                specs.append({"stage": s, "event": "time", "seconds": round(frac * secs * 0.6, 3)})
            else:
                if rename >= 2:
                    n = max(1, min(rename, int(round(frac * rename))))
                    specs.append({"stage": s, "event": "replace", "n": n, "when": "before", "total": R})
                else:
                    specs.append({"stage": s, "event": "manifest", "when": "before"})
        specs += [{"stage": s, "event": "rename", "when": w} for w in ("before", "after")]
    return specs


def crash_chain(specs: list[dict], cli_args: list[str], store: Path, env: dict | None = None,
                log=print) -> dict:
    """Run each kill spec in turn on `store` (each a fresh process that resumes the last),
    checking the invariants after each; then one run without kills."""
    results = []
    before = complete_artifacts(store)
    for spec in specs:
        ext = (spec["stage"], spec["seconds"]) if spec["event"] == "external" else None
        # timed kills fall back to the stage's rename, so every kill lands inside its stage
        child_spec = dict(spec, when="before") if spec["event"] in ("time", "external") else spec
        r = run_child(child_spec, cli_args, env=env, external=ext)
        after = complete_artifacts(store)
        problems = check_store(store)
        lost = nothing_lost(before, after)
        new = sorted("/".join(k[1:]) for k in set(after) - set(before))
        results.append({"spec": spec, "killed": r["killed"], "rc": r["rc"], "seconds": r["seconds"],
                        "fallback_at_rename": r["killed"] and spec["event"] in ("time", "external")
                        and not r.get("timer_fired"),
                        "problems": problems, "lost": lost, "completed_now": new,
                        "resumed_checkpoint": any("resuming from checkpoint" in ln for ln in r["lines"]),
                        **({} if r["killed"] or r["rc"] == 0 else {"tail": r["tail"]})})
        log(f"  kill {spec}: {'killed' if r['killed'] else 'rc=' + str(r['rc'])}, "
            f"{len(problems)} problems, {len(lost)} lost, completed {new}")
        before = after
    final = run_child({"event": "none"}, cli_args, env=env)
    return {"kills": results, "final": final, "problems": check_store(store)}


def table_rows(out: dict) -> list[dict]:
    """bench/README.md's table rows: the whole chain, and what matched per stage."""
    sc = out["scene"]
    case = f"synth {sc['name']} {sc['size']} x{sc['frames']}, {out['kill_points']} SIGKILLs"
    rows = [{"stage": "runner", "backend": "sigkill+resume", "case": case, "seconds": out.get("seconds"),
             "metric": "artifacts lost", "value": out["artifacts_lost"],
             "notes": f"{out['killed']}/{out['kill_points']} kills landed, {out['store_problems_after_kills']} store "
                      f"problems, final run rc {out['final_rc']}, all stages match: {out.get('all_stages_match')}, "
                      f"export matches: {out.get('export_matches')}"}]
    for stage, v in (out.get("crashed_vs_reference") or {}).items():
        rows.append({"stage": stage, "backend": "sigkill+resume", "case": case, "metric": "matches reference",
                     "value": int(bool(v["ok"])), "notes": ("bitwise" if v["bitwise"] else
                                                             f"reproducible: {out['reproducible'].get(stage)}")})
    return rows


def compare_runs(work: Path, env: dict, config: Path) -> dict:
    """The final comparison of the stores ref, ref2 (a second clean run) and crashed in `work`."""
    ref, ref2, crashed = work / "ref", work / "ref2", work / "crashed"
    out: dict = {}
    if not (ref / "crash" / "latest.json").is_file():
        return {"comparison": "no reference run"}
    a, c = stage_files(ref, "crash"), stage_files(crashed, "crash")
    b = stage_files(ref2, "crash") if (ref2 / "crash" / "latest.json").is_file() else None
    repro = compare_stages(a, b) if b else {}
    out["reproducible"] = {s: ("bitwise" if v["bitwise"] else "equivalent" if v["ok"] else
                               f"differs: {sum(w == 'DIFFERS' for w in v['differs'].values())} files")
                           for s, v in repro.items()}
    out["not_bitwise_why"] = {s: dict(v["differs"]) for s, v in repro.items() if not v["bitwise"]}
    r2r = {f"{s}/{f}": _numeric_diff(Path(a[s]["dir"]) / f, Path(b[s]["dir"]) / f)
           for s, v in repro.items() for f, w in v["differs"].items() if w == "DIFFERS"} if b else {}
    out["run_to_run_differences"] = r2r
    out["tolerance"] = TOLERANCE
    out["crashed_vs_reference"] = compare_stages(a, c, run_to_run=r2r)
    out["all_stages_match"] = all(v["ok"] for v in out["crashed_vs_reference"].values())
    exports = {}
    for d in (ref, ref2, crashed):
        e = work / f"export-{d.name}"
        shutil.rmtree(e, ignore_errors=True)
        subprocess.run([sys.executable, "-m", "dshgs.cli", "export", "crash", "--out", str(e),
                        "--config", str(config), "--artifacts", str(d)], capture_output=True, cwd=ROOT, env=env)
        exports[d.name] = e
    if all(e.is_dir() for e in exports.values()):
        clean = compare_exports(exports["ref"], exports["ref2"])
        r2r_export = {**clean["differs"], **clean["close"]}
        out["export_run_to_run"] = {k: (v if isinstance(v, int) else len(v)) for k, v in clean.items()}
        out["export_comparison"] = compare_exports(exports["ref"], exports["crashed"], tolerance=r2r_export)
        out["export_matches"] = not out["export_comparison"]["differs"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description="SIGKILL `dshgs run` at many points; compare with an uninterrupted run")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--scene", default="tripod")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--size", default="96x54")
    ap.add_argument("--kills", type=int, default=30)
    ap.add_argument("--set", dest="sets", action="append", default=None,
                    help="--set for every run (default: TINY_TRAINING, a few checkpointed iterations)")
    ap.add_argument("--work", default=None, help="scratch folder (default: a temporary one)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "reliability.json"))
    ap.add_argument("--compare-only", action="store_true",
                    help="redo only the final comparison of an earlier run's --work folder (updates --out)")
    args, rest = ap.parse_known_args()
    if args.child is not None:
        argv = rest[1:] if rest[:1] == ["--"] else rest
        sys.exit(child(json.loads(args.child), argv))
    if args.compare_only:
        work = Path(args.work)
        snap = work / "snapshot"
        env = dict(os.environ, PYTHONHASHSEED="0", PYTHONPATH=str(snap / "lib"))
        out = json.loads(Path(args.out).read_text()) if Path(args.out).is_file() else {}
        out.update(compare_runs(work, env, snap / "pipeline.yaml"))
        if "scene" in out:
            out["table_rows"] = table_rows(out)
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
        print(json.dumps({k: v for k, v in out.items() if k not in ("kills", "counts")}, indent=1)[:6000])
        return

    import tempfile

    if args.sets is None:
        args.sets = list(TINY_TRAINING)
    work = Path(args.work or tempfile.mkdtemp(prefix="dshgs-crash-"))
    work.mkdir(parents=True, exist_ok=True)
    scene = work / "scene"
    if not scene.exists():
        subprocess.run([sys.executable, "-m", "dshgs.cli", "synth", args.scene, "--out", str(scene),
                        "--frames", str(args.frames), "--size", args.size], check=True, cwd=ROOT)
    # a snapshot of the package, pipeline.yaml and stages/: edits to the repository while the
    # harness runs (other people's work) must not change keys or results between its runs
    snap = work / "snapshot"
    shutil.rmtree(snap, ignore_errors=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    shutil.copytree(ROOT / "lib" / "dshgs", snap / "lib" / "dshgs", ignore=ignore)
    shutil.copytree(ROOT / "stages", snap / "stages", ignore=ignore)
    config = snap / "pipeline.yaml"
    shutil.copy2(ROOT / "pipeline.yaml", config)
    env = dict(os.environ, PYTHONHASHSEED="0", PYTHONPATH=str(snap / "lib"))

    def cli_args(store: Path) -> list[str]:
        a = ["run", str(scene), "--name", "crash", "--config", str(config),
             "--artifacts", str(store), "--no-progress", "--device", "cpu"]
        for s in args.sets:
            a += ["--set", s]
        return a

    t0 = time.time()
    ref, ref2, crashed = work / "ref", work / "ref2", work / "crashed"
    for d in (ref, ref2, crashed):
        shutil.rmtree(d, ignore_errors=True)
    record = work / "counts.json"
    print(f"reference run in {ref}")
    r = run_child({"event": "count", "record": str(record)}, cli_args(ref), env=env)
    counts = json.loads(record.read_text())
    ran = [s for s in counts if s != "end"]
    ref_failure = None if r["rc"] == 0 else r["tail"]
    if ref_failure:
        print(f"the uninterrupted run itself fails (stages before it are still covered):\n{ref_failure}")
    print(f"second reference run in {ref2}")
    r2 = run_child({"event": "none"}, cli_args(ref2), env=env)
    order = [*ran, "end"] if not ref_failure else ran
    specs = plan_kills(counts, order, args.kills)
    print(f"{len(specs)} kill points over {order}")
    chain = crash_chain(specs, cli_args(crashed), crashed, env=env)

    out: dict = {"command": "python bench/crash_harness.py " + " ".join(sys.argv[1:]),
                 "scene": {"name": args.scene, "frames": args.frames, "size": args.size}, "sets": args.sets,
                 "stages_run": ran, "reference_failure": ref_failure, "counts": counts,
                 "kill_points": len(specs), "killed": sum(k["killed"] for k in chain["kills"]),
                 "store_problems_after_kills": sum(len(k["problems"]) for k in chain["kills"]),
                 "artifacts_lost": sum(len(k["lost"]) for k in chain["kills"]),
                 "runs_resumed_from_checkpoint": sum(k["resumed_checkpoint"] for k in chain["kills"]),
                 "timed_kills_that_fell_back_to_the_rename": sum(bool(k["fallback_at_rename"]) for k in chain["kills"]),
                 "final_rc": chain["final"]["rc"], "final_problems": chain["problems"]}
    if chain["final"]["rc"] == 0:
        out.update(compare_runs(work, env, config))
    out["kills"] = chain["kills"]
    out["seconds"] = round(time.time() - t0, 1)
    out["table_rows"] = table_rows(out)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps({k: v for k, v in out.items() if k not in ("kills", "counts")}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
