"""Fuzz every reader: no input file, config or artifact may end in a traceback, a hang or a
half-written artifact (issue 21).

    .venv/bin/python bench/fuzz.py                        # every target, 150 cases each -> bench/results/fuzz.json
    .venv/bin/python bench/fuzz.py --cases 20 --only ply  # a quick look at one reader
    .venv/bin/python bench/fuzz.py --replay ply:bitflip:123   # one case, in-process, with its traceback

Targets (bench/fuzz_targets.py) cover frames (PNG/JPEG/16-bit/gray/RGBA, EXR and other
non-frames in a frames folder), videos (mp4v, MJPG), the scene layout's cameras.json, masks
and backgrounds, the DAVIS tree, the Waymo text files, pipeline.yaml, --set values, and the
artifacts stages read back: 01's EXR id maps, 02's pair NPZs, 04's cameras.json /
normalization.json and COLMAP binary model, 05's PLY and checkpoint, the store's manifests
and latest.json. Mutations (bench/fuzz_mutate.py): truncation, bit flips, overwritten /
inserted / duplicated runs, empty files, garbage, wrong dtypes and shapes, huge declared
sizes, NaN/Inf, folders / dangling symlinks / FIFOs / /dev/zero in place of files, odd names.

The rule for every case: a DshgsError of one line that names the file (or key) and says
what to do ("error"), or a result that passes the target's check ("ok"). Anything else is
counted: "traceback" (another exception, or a stage's wrapped "failed: XError"),
"unclear_error" (a DshgsError that is several lines, or does not name the file or a fix),
"wrong" (a result that fails the check: silently wrong), "hang" (over --timeout seconds),
"crashed" (the worker process died: a segfault or the OOM killer), "half_written" (the
store holds an artifact without a sound manifest, or a failed run left a complete one).

Each case runs in a worker process (imports paid once) under a watchdog: a case over the
time limit kills the worker, which is restarted. Cases are deterministic: (target,
mutator, seed) replays one exactly.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import select
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
import zlib
from collections import Counter, defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(REPO / "lib"))

BAD = ("traceback", "unclear_error", "wrong", "hang", "crashed", "half_written")
FIX_WORDS = re.compile(r"\b(re-?[a-z]+|check|fix|use|pass|give|point|remove|convert|set|lower|raise|save|put|"
                       r"make|delete|rename|expected|must|needs?|allowed|known|free|downscale|resize|choose|"
                       r"declare|create|add|try|keep|export|encode|write|train|needed)\b", re.IGNORECASE)
WRAPPED = re.compile(r"failed: [A-Za-z_.]*(Error|Exception|Interrupt)\b")


# --------------------------------------------------------------------------- one case (worker side)

def plan_cases(targets, cases: int, seed: int, stride: int = 1) -> list[dict]:
    """Case k of a target uses mutator (k * stride) mod the target's list (stride 1: each in
    turn), seeded by (seed, target, k)."""
    out = []
    for t in targets:
        muts = t.mutators
        for k in range(cases):
            out.append({"target": t.name, "mutator": muts[(k * stride) % len(muts)], "seed": seed * 1_000_003 + k})
    return out


def _victim_and_mutate(t, inp, mutator: str, rng):
    import fuzz_mutate as M

    files = inp.files
    if mutator == "tree":  # tree edits are for the JSON/YAML files among them
        files = [f for f in files if f.suffix in (".json", ".yaml")]
    victim = files[int(rng.integers(0, len(files)))] if files else None
    if mutator in M.BYTE_MUTATORS:
        victim.write_bytes(M.BYTE_MUTATORS[mutator](victim.read_bytes(), rng))
        desc = mutator
    elif mutator in M.FS_MUTATORS:
        desc = M.FS_MUTATORS[mutator](victim, rng)
        if mutator != "fs_symlink_valid":
            inp.info["removed"] = victim.name  # no longer a readable file
    elif mutator == "tree" and t.tree is not None:
        parse, dump = t.tree
        new, desc = M.mutate_tree(parse(victim.read_bytes()), rng)
        victim.write_bytes(dump(new))
    else:
        desc = t.special[mutator](inp, victim, rng)
    return victim, desc


def _names(t, inp, victim) -> set[str]:
    """Strings an error may cite to name what is wrong: the mutated file, its folder,
    the source, or the target's own keys."""
    names = set(t.error_names)
    for p in filter(None, [victim, inp.source]):
        names |= {p.name, p.parent.name}
    if "renamed" in inp.info:
        names.add(inp.info["renamed"])
    names |= {n.replace("\n", "\\n") for n in names}
    return {n for n in names if n}


def _location(tb) -> str:
    frames = [f for f in traceback.extract_tb(tb) if "/lib/dshgs/" in f.filename or "/bench/" in f.filename]
    f = (frames or traceback.extract_tb(tb))[-1]
    return f"{Path(f.filename).name}:{f.lineno} {f.name}"


def classify_error(msg: str, names: set[str]) -> tuple[str, str]:
    if WRAPPED.search(msg):
        return "traceback", "a stage wrapped an unexpected exception"
    problems = []
    if "\n" in msg or "\r" in msg:
        problems.append("several lines")
    if not any(n in msg for n in names):
        problems.append(f"names none of {sorted(names)[:4]}")
    if not FIX_WORDS.search(msg):
        problems.append("says no fix")
    return ("unclear_error", "; ".join(problems)) if problems else ("error", "")


def run_case(case: dict, base: Path) -> dict:
    import numpy as np

    import fuzz_targets as T
    from dshgs.errors import DshgsError

    if case["target"] == "_sleep" and os.environ.get("DSHGS_FUZZ_TEST_SLEEP"):  # the watchdog's own test
        time.sleep(3600)
    t = T.TARGETS[case["target"]]
    rng = np.random.default_rng([case["seed"], zlib.crc32(t.name.encode())])
    tmp = Path(tempfile.mkdtemp(prefix="case-", dir=base))
    out = dict(case)
    t0 = time.perf_counter()
    try:
        inp = t.make(tmp / "in", rng)
        victim, out["desc"] = _victim_and_mutate(t, inp, case["mutator"], rng)
        names = _names(t, inp, victim)
        before = _store_problems(inp) if t.writes_store else []
        warnings = _capture_warnings()
        try:
            result = t.read(inp)
        except DshgsError as e:
            out["message"] = str(e)[:400]
            out["outcome"], out["why"] = classify_error(str(e), names)
        except BaseException as e:  # noqa: BLE001 - exactly what the fuzzer looks for
            if isinstance(e, KeyboardInterrupt):
                raise
            out["outcome"] = "traceback"
            out["message"] = f"{type(e).__name__}: {str(e)[:300]}"
            out["why"] = _location(e.__traceback__)
        else:
            try:
                t.check(result, inp)
                out["outcome"] = "ok"
            except AssertionError as e:
                out["outcome"], out["why"] = "wrong", str(e)[:300]
        finally:
            out["warnings"] = warnings.stop()
        if t.writes_store:
            new = [p for p in _store_problems(inp) if p not in before]
            if out["outcome"] in ("error", "unclear_error", "traceback") and _complete_sources(inp):
                new.append("a failed run left a complete 00_source artifact")
            if new:
                out["outcome"], out["why"] = "half_written", "; ".join(new)[:300]
    except Exception as e:  # noqa: BLE001 - a harness bug, reported as such (never hidden)
        out["outcome"] = "harness_error"
        out["message"] = f"{type(e).__name__}: {e}"
        out["why"] = traceback.format_exc()[-600:]
    out["seconds"] = round(time.perf_counter() - t0, 4)
    _rmtree(tmp)
    return out


def _store_problems(inp) -> list[str]:
    from crash_harness import check_store

    art = inp.root / "art"
    if not art.exists():
        return []
    # check_store reads every manifest: one the fuzzer made a FIFO would block the checker itself
    odd = [p.relative_to(art).as_posix() for p in art.rglob("*")
           if p.name in ("manifest.json", "latest.json", ".digests.json") and not p.is_file()
           and not any(part.startswith(".") for part in p.relative_to(art).parts[:-1])]
    if odd:
        return [f"{o}: not a regular file" for o in odd]
    try:
        return check_store(art)
    except Exception as e:  # noqa: BLE001 - a store the fuzzer itself damaged can defeat the checker
        return [f"check_store failed: {type(e).__name__}: {e}"]


def _complete_sources(inp) -> bool:
    from crash_harness import complete_artifacts

    art = inp.root / "art"
    if not art.exists() or "key" in inp.info:  # the manifest target starts from a finished store
        return False
    return any(k[1] == "00_source" for k in complete_artifacts(art))


class _capture_warnings:
    """WARNING records of the dshgs loggers while a case runs (the named-skip contract)."""

    def __init__(self):
        import logging

        self.records = []
        self.handler = logging.Handler(logging.WARNING)
        self.handler.emit = lambda r: self.records.append(r.getMessage()[:300])
        self.logger = logging.getLogger("dshgs")
        self.logger.addHandler(self.handler)

    def stop(self) -> list[str]:
        self.logger.removeHandler(self.handler)
        return self.records[:5]


def _rmtree(path: Path) -> None:
    for root, dirs, _ in os.walk(path):  # a fuzzed folder may have lost its permissions
        for d in dirs:
            try:
                os.chmod(Path(root) / d, 0o755)
            except OSError:
                pass
    shutil.rmtree(path, ignore_errors=True)


def worker_main() -> None:
    """Read cases (JSON lines) on stdin, answer results on the protocol fd."""
    import resource
    import signal

    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # anything a reader prints goes to stderr, never into the protocol
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a huge write fails with EFBIG instead of killing us
    resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 28, 1 << 28))
    base = Path(os.environ["DSHGS_FUZZ_BASE"])
    import fuzz_targets  # noqa: F401 - imports paid once, before the first case's clock starts
    import dshgs.pipeline  # noqa: F401
    fuzz_targets._pipeline()
    proto.write(json.dumps({"ready": True}) + "\n")
    for line in sys.stdin:
        proto.write(json.dumps(run_case(json.loads(line), base)) + "\n")


# --------------------------------------------------------------------------- watchdog (parent side)

class Worker:
    def __init__(self, base: Path, log, env: dict | None = None):
        env = dict(os.environ, **(env or {}), DSHGS_FUZZ_BASE=str(base), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
                   OPENCV_FOR_THREADS_NUM="1", PYTHONPATH=str(REPO / "lib"))
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log,
                                     env=env, text=True, start_new_session=True)
        ready = self._read(300)
        if ready is None or not ready.get("ready"):
            self.kill()
            raise RuntimeError("fuzz worker did not start")

    def _read(self, timeout: float):
        r, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not r:
            return None
        line = self.proc.stdout.readline()
        return json.loads(line) if line else {"eof": True}

    def run(self, case: dict, timeout: float) -> dict | None:
        """The case's result, {"eof": True} if the worker died, None on timeout."""
        try:
            self.proc.stdin.write(json.dumps(case) + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            return {"eof": True}
        return self._read(timeout)

    def kill(self) -> None:
        try:
            os.killpg(self.proc.pid, 9)
        except ProcessLookupError:
            pass
        self.proc.wait()

    def close(self) -> None:
        try:
            self.proc.stdin.close()
            self.proc.wait(timeout=30)
        except Exception:  # noqa: BLE001
            self.kill()


def run_cases(cases: list[dict], timeout: float = 30.0, progress=None, log_path: Path | None = None,
              env: dict | None = None) -> list[dict]:
    """Every case in a worker under the watchdog; a hang or crash restarts the worker."""
    base = Path(tempfile.mkdtemp(prefix="dshgs-fuzz-"))
    log_path = log_path or Path(tempfile.gettempdir()) / f"dshgs-fuzz-worker-{os.getpid()}.log"
    log = open(log_path, "ab")

    def start() -> Worker:
        # the working tree may be mid-edit by someone else for a moment: retry, then say where the log is
        for attempt in range(3):
            try:
                return Worker(base, log, env)
            except RuntimeError:
                time.sleep(5 * (attempt + 1))
        raise RuntimeError(f"fuzz worker did not start three times; see {log_path}")

    results = []
    worker = start()
    try:
        for n, case in enumerate(cases):
            t0 = time.perf_counter()
            res = worker.run(case, timeout)
            if res is None or res.get("eof"):
                code = worker.proc.poll()
                worker.kill()
                res = dict(case, outcome="hang" if res is None else "crashed",
                           why=f"over {timeout:.0f} s" if res is None else f"worker exit status {code}",
                           seconds=round(time.perf_counter() - t0, 2))
                worker = start()
            results.append(res)
            if progress:
                progress(n + 1, len(cases), res)
    except BaseException:
        print(f"[fuzz] the workers' log is kept: {log_path}", file=sys.stderr)
        raise
    else:
        log_path.unlink(missing_ok=True)  # a run that finished needs no log
    finally:
        worker.close()
        log.close()
        _rmtree(base)
    return results


def summarize(results: list[dict]) -> dict:
    by_target: dict = defaultdict(Counter)
    for r in results:
        by_target[r["target"]][r["outcome"]] += 1
    total = Counter(r["outcome"] for r in results)
    examples: dict = defaultdict(list)
    for r in results:  # a few distinct error messages per target: what a user reads
        if r["outcome"] == "error" and len(examples[r["target"]]) < 4:
            m = re.sub(r"/tmp/\S+?/in/", ".../", r.get("message", ""))
            if m not in examples[r["target"]]:
                examples[r["target"]].append(m)
    return {"cases": len(results), "outcomes": dict(total),
            **{k: total.get(k, 0) for k in ("traceback", "hang", "half_written", "crashed", "wrong",
                                             "unclear_error", "harness_error")},
            "by_target": {t: dict(c) for t, c in sorted(by_target.items())},
            "mutators": dict(Counter(r["mutator"] for r in results)),
            "error_examples": dict(examples)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=150, help="cases per target (default 150)")
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--only", nargs="*", help="target names")
    ap.add_argument("--timeout", type=float, default=20.0, help="seconds per case before it counts as a hang")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "fuzz.json"))
    ap.add_argument("--replay", help="TARGET:MUTATOR:SEED, in-process, with its full traceback")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker_main()
        return 0
    import fuzz_targets as T

    if args.replay:
        tname, mut, seed = args.replay.split(":")
        base = Path(tempfile.mkdtemp(prefix="dshgs-fuzz-"))
        print(json.dumps(run_case({"target": tname, "mutator": mut, "seed": int(seed)}, base), indent=1))
        return 0
    targets = [T.TARGETS[n] for n in (args.only or T.TARGETS)]
    cases = plan_cases(targets, args.cases, args.seed)
    t0 = time.time()

    def progress(n, total, r):
        if r["outcome"] in BAD or r["outcome"] == "harness_error" or n % 100 == 0 or n == total:
            bad = "" if r["outcome"] in ("ok", "error") else \
                f"  {r['outcome']}: {r['target']}:{r['mutator']}:{r['seed']} {r.get('message', '')[:120]} {r.get('why', '')[:100]}"
            print(f"[fuzz] {n}/{total} {time.time() - t0:.0f} s{bad}", file=sys.stderr, flush=True)

    results = run_cases(cases, args.timeout, progress)
    summary = summarize(results)
    summary.update(seed=args.seed, cases_per_target=args.cases, timeout_s=args.timeout,
                   wall_s=round(time.time() - t0, 1), machine=f"{os.cpu_count()} cores, shared (timings noisy)",
                   failures=[r for r in results if r["outcome"] in BAD or r["outcome"] == "harness_error"],
                   rows=[[r["target"], r["mutator"], r["seed"], r["outcome"], r.get("seconds")] for r in results])
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps({k: summary[k] for k in ("cases", "outcomes", "by_target")}, indent=1))
    return 0 if not summary["failures"] else 1


if __name__ == "__main__":
    sys.exit(main())
