"""Crash at any moment: SIGKILL `dshgs run` at many points, re-run, compare with an
uninterrupted run.

    python bench/crash_harness.py                       # tripod 128x72, 8 frames, >= 24 kills
    python bench/crash_harness.py --scene courtyard --size 256x144 --frames 24 --kills 30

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

Child mode (used here and by tests/test_crash_harness.py): installs the kill hooks in this
process, then runs the CLI:
    python bench/crash_harness.py --child '{"stage": "01_sam2", "event": "replace", "n": 3,
                                            "when": "before"}' -- run SOURCE --artifacts DIR ...
Events: "replace" (the n-th os.replace of the stage, when "before" or "after" it runs; n<0
counts from the stage's last), "time" (`seconds` after the stage starts), "count" (no
kill; write per-stage counts to spec["record"]). Stage "end" is the work after the last
stage (latest.json, the digest cache).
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

    state = {"stage": None, "n": 0, "t0": 0.0}
    counts: dict[str, dict] = {}

    def die() -> None:
        os.kill(os.getpid(), signal.SIGKILL)

    def targeted() -> bool:
        return spec.get("stage") == state["stage"]

    def enter(stage: str) -> None:
        if state["stage"] is not None:
            counts.setdefault(state["stage"], {})["seconds"] = time.time() - state["t0"]
        state.update(stage=stage, n=0, t0=time.time())
        counts.setdefault(stage, {"replace": 0})
        if targeted() and spec["event"] == "time" and stage != "end":
            t = threading.Timer(float(spec["seconds"]), die)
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
        if st is not None:
            state["n"] += 1
            counts.setdefault(st, {"replace": 0})["replace"] = state["n"]
        n = spec.get("n", 0)
        if n < 0 and total:
            n = total + 1 + n
        hit = targeted() and spec["event"] == "replace" and state["n"] == n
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

    def reader() -> None:
        nonlocal timer
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))
            if external and timer is None and f"dshgs.{external[0]}: running" in line:
                timer = threading.Timer(external[1], lambda: proc.send_signal(signal.SIGKILL))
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
    return {"rc": rc, "killed": rc == -signal.SIGKILL, "seconds": round(time.time() - t0, 2),
            "tail": "\n".join(lines[-6:])}


def stage_files(root: Path, dataset: str) -> dict[str, dict]:
    """{stage folder: {"key", "files": {rel: sha256}}} of the keys in latest.json."""
    latest = json.loads((root / dataset / "latest.json").read_text())
    out = {}
    for name, key in latest["keys"].items():
        folder = "00_source" if name == "source" else name
        man = json.loads((root / dataset / folder / key / MANIFEST).read_text())
        out[folder] = {"key": key, "files": {r: i["sha256"] for r, i in man["files"].items() if r != "log.txt"}}
    return out


def compare_stages(ref: dict, other: dict) -> dict[str, dict]:
    """Per stage: same key, and which files differ (by sha256)."""
    out = {}
    for stage, a in ref.items():
        b = other.get(stage)
        if b is None:
            out[stage] = {"same_key": False, "differs": ["<missing>"]}
            continue
        differs = sorted(r for r in set(a["files"]) | set(b["files"]) if a["files"].get(r) != b["files"].get(r))
        out[stage] = {"same_key": a["key"] == b["key"], "bitwise": not differs, "differs": differs}
    return out


# Export items that hold timings or encoder metadata: not compared bitwise.
EXPORT_NOT_COMPARED = ("summary.json", "report.html", "videos/")


def compare_exports(a: Path, b: Path, tolerance: dict | None = None) -> dict:
    """File by file: {"equal": [...], "differs": {rel: detail}, "skipped": [...]} ; with
    `tolerance` {"psnr_db": x, "rel_l2": y}, differing images/arrays within it count as
    "close" instead."""
    import numpy as np

    files_a = {p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file()}
    files_b = {p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file()}
    res: dict = {"equal": 0, "close": {}, "differs": {}, "skipped": 0}
    for rel in sorted(files_a | files_b):
        if rel.startswith(EXPORT_NOT_COMPARED) or rel.endswith(".html"):
            res["skipped"] += 1
            continue
        if rel not in files_a or rel not in files_b:
            res["differs"][rel] = "only in one export"
            continue
        if _sha256(a / rel) == _sha256(b / rel):
            res["equal"] += 1
            continue
        detail = _numeric_diff(a / rel, b / rel)
        ok = tolerance and detail and (detail.get("psnr_db", 1e9) >= tolerance["psnr_db"]
                                       and detail.get("rel_l2", 0.0) <= tolerance["rel_l2"])
        (res["close"] if ok else res["differs"])[rel] = detail or "bytes differ"
    _ = np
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
        if a.suffix == ".npz":
            za, zb = np.load(a), np.load(b)
            worst = 0.0
            for k in za.files:
                u, v = za[k].astype(np.float64), zb[k].astype(np.float64)
                if u.shape != v.shape:
                    return {"shape_of": k}
                worst = max(worst, float(np.linalg.norm(u - v) / max(np.linalg.norm(u), 1e-12)))
            return {"rel_l2": worst}
    except Exception as e:  # a comparison helper: report, do not crash the harness
        return {"error": f"{type(e).__name__}: {e}"}
    return None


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
    per = {s: 2 for s in stages}
    while sum(per.values()) < n_kills:
        s = max((s for s in stages if s != "end"), key=lambda s: weight[s] / per[s])
        per[s] += 1
    specs: list[dict] = []
    k = 0
    for s in stages:
        R = counts[s].get("replace", 0)
        secs = counts[s].get("seconds", 0.0)
        if s == "end":  # latest.json: just before and just after its rename
            specs += [{"stage": s, "event": "replace", "n": R, "when": w, "total": R} for w in ("before", "after")]
            continue
        # the rename of the work folder is the one before the digest cache save (the last)
        rename = max(1, R - 1)
        spread = per[s] - 2
        for i in range(spread):
            k += 1
            frac = (i + 1) / (spread + 1)
            if k % external_every == 0 and secs > 1.0:
                specs.append({"stage": s, "event": "external", "seconds": round(frac * secs * 0.5, 3)})
            elif i % 2 == 0 and secs > 0.1:
                specs.append({"stage": s, "event": "time", "seconds": round(frac * secs * 0.8, 3)})
            else:
                n = max(1, min(rename - 1, int(round(frac * (rename - 1)))))
                specs.append({"stage": s, "event": "replace", "n": n, "when": "before", "total": R})
        specs += [{"stage": s, "event": "replace", "n": rename, "when": w, "total": R} for w in ("before", "after")]
    return specs


def crash_chain(specs: list[dict], cli_args: list[str], store: Path, env: dict | None = None,
                log=print) -> dict:
    """Run each kill spec in turn on `store` (each a fresh process that resumes the last),
    checking the invariants after each; then one run without kills."""
    results = []
    before = complete_artifacts(store)
    for spec in specs:
        ext = (spec["stage"], spec["seconds"]) if spec["event"] == "external" else None
        child_spec = {"event": "none"} if ext else spec
        r = run_child(child_spec, cli_args, env=env, external=ext)
        after = complete_artifacts(store)
        problems = check_store(store)
        lost = nothing_lost(before, after)
        new = sorted("/".join(k[1:]) for k in set(after) - set(before))
        results.append({"spec": spec, "killed": r["killed"], "rc": r["rc"], "seconds": r["seconds"],
                        "problems": problems, "lost": lost, "completed_now": new,
                        **({} if r["killed"] or r["rc"] == 0 else {"tail": r["tail"]})})
        log(f"  kill {spec}: {'killed' if r['killed'] else 'rc=' + str(r['rc'])}, "
            f"{len(problems)} problems, {len(lost)} lost, completed {new}")
        before = after
    final = run_child({"event": "none"}, cli_args, env=env)
    return {"kills": results, "final": final, "problems": check_store(store)}


def main() -> None:
    ap = argparse.ArgumentParser(description="SIGKILL `dshgs run` at many points; compare with an uninterrupted run")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--scene", default="tripod")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--size", default="128x72")
    ap.add_argument("--kills", type=int, default=24)
    ap.add_argument("--set", dest="sets", action="append", default=[],
                    help="extra --set for every run (e.g. tiny training iterations)")
    ap.add_argument("--work", default=None, help="scratch folder (default: a temporary one)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "reliability.json"))
    args, rest = ap.parse_known_args()
    if args.child is not None:
        argv = rest[1:] if rest[:1] == ["--"] else rest
        sys.exit(child(json.loads(args.child), argv))

    import tempfile

    work = Path(args.work or tempfile.mkdtemp(prefix="dshgs-crash-"))
    work.mkdir(parents=True, exist_ok=True)
    scene = work / "scene"
    if not scene.exists():
        subprocess.run([sys.executable, "-m", "dshgs.cli", "synth", args.scene, "--out", str(scene),
                        "--frames", str(args.frames), "--size", args.size], check=True, cwd=ROOT)
    env = dict(os.environ, PYTHONHASHSEED="0")

    def cli_args(store: Path) -> list[str]:
        a = ["run", str(scene), "--name", "crash", "--config", str(ROOT / "pipeline.yaml"),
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

    out: dict = {"scene": {"name": args.scene, "frames": args.frames, "size": args.size}, "sets": args.sets,
                 "stages_run": ran, "reference_failure": ref_failure, "counts": counts,
                 "kill_points": len(specs), "killed": sum(k["killed"] for k in chain["kills"]),
                 "store_problems_after_kills": sum(len(k["problems"]) for k in chain["kills"]),
                 "artifacts_lost": sum(len(k["lost"]) for k in chain["kills"]),
                 "final_rc": chain["final"]["rc"], "final_problems": chain["problems"]}
    if not ref_failure and chain["final"]["rc"] == 0:
        a, b, c = stage_files(ref, "crash"), stage_files(ref2, "crash") if r2["rc"] == 0 else None, \
            stage_files(crashed, "crash")
        repro = compare_stages(a, b) if b else {}
        out["reproducible_stages"] = {s: v["bitwise"] for s, v in repro.items()}
        out["crashed_vs_reference"] = compare_stages(a, c)
        for d in (ref, crashed):
            subprocess.run([sys.executable, "-m", "dshgs.cli", "export", "crash", "--out", str(work / f"export-{d.name}"),
                            "--config", str(ROOT / "pipeline.yaml"), "--artifacts", str(d)],
                           capture_output=True, cwd=ROOT)
        if (work / "export-ref").is_dir() and (work / "export-crashed").is_dir():
            out["export_comparison"] = compare_exports(work / "export-ref", work / "export-crashed",
                                                       tolerance={"psnr_db": 30.0, "rel_l2": 0.05})
    out["kills"] = chain["kills"]
    out["seconds"] = round(time.time() - t0, 1)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps({k: v for k, v in out.items() if k not in ("kills", "counts")}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
