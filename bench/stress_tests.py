"""Stress check for flaky tests: run the SfM and training tests many times under `-n 2`
while another process keeps a core busy, and count passes per test.

    python bench/stress_tests.py                       # 20 rounds of the default set
    python bench/stress_tests.py --rounds 5 --tests tests/sfm/test_sfm_models.py

A test that depends on thread timing, load or the clock shows up here as fewer passes than
rounds. Writes bench/results/stress.json (per test: passes, failures, the first failure's
message). Every round is a fresh pytest process with its own temporary folders.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCH_TIMEOUT_S = 7200
# SfM (COLMAP's threads) and training on the CPU kernel (per-thread gradient buffers)
DEFAULT_TESTS = [
    "tests/sfm/test_sfm_models.py",        # the test that once failed under load (6/14 frames registered)
    "tests/sfm/test_sfm_determinism.py",   # byte-identical models from two runs, ids in frame order
]


def _burn(stop: mp.Event) -> None:
    x = 0
    while not stop.is_set():
        for _ in range(100000):
            x = (x * 1103515245 + 12345) & 0x7FFFFFFF


def _round(tests: list[str], workers: int, timeout: float) -> dict[str, dict]:
    with tempfile.TemporaryDirectory(prefix="dshgs-stress-") as tmp:
        xml = Path(tmp) / "junit.xml"
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={xml}",
               "--basetemp", str(Path(tmp) / "t"), *tests]
        if workers > 1:
            cmd[3:3] = ["-n", str(workers), "--dist", "loadfile"]
        try:
            r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return {"<round>": {"outcome": "timeout", "message": f"pytest ran past {timeout:.0f} s"}}
        if not xml.is_file():
            return {"<round>": {"outcome": "error", "message": (r.stdout + r.stderr)[-2000:]}}
        out = {}
        for case in ET.parse(xml).getroot().iter("testcase"):
            name = f"{case.get('classname')}::{case.get('name')}"
            bad = next((c for c in case if c.tag in ("failure", "error")), None)
            skipped = next((c for c in case if c.tag == "skipped"), None)
            outcome = "failed" if bad is not None else "skipped" if skipped is not None else "passed"
            msg = (bad.get("message") or "")[:500] if bad is not None else None
            out[name] = {"outcome": outcome, "message": msg, "seconds": float(case.get("time") or 0)}
        return out


def _write(args, tally, rounds, t0) -> dict:
    out = {
        "what": "SfM and training tests run repeatedly under pytest -n 2 with background CPU load",
        "date": time.strftime("%Y-%m-%d %H:%M"), "host": platform.node(), "cpus": os.cpu_count(),
        "rounds": len(rounds), "rounds_asked": args.rounds, "workers": args.workers, "background_load_processes": args.load,
        "tests": args.tests, "seconds": round(time.time() - t0, 1),
        "all_passed_every_round": all(e["passed"] + e["skipped"] == len(rounds) for e in tally.values()),
        "per_test": tally, "per_round": rounds,
        "table_rows": [{"stage": "tests", "backend": "stress", "case": f"{len(tally)} SfM/training tests x "
                        f"{len(rounds)} rounds, -n {args.workers}, +{args.load} busy process",
                        "seconds": round(time.time() - t0, 1), "metric": "tests passing every round",
                        "value": sum(e["passed"] + e["skipped"] == len(rounds) for e in tally.values()),
                        "notes": f"of {len(tally)}"}],
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--tests", nargs="+", default=DEFAULT_TESTS)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--load", type=int, default=1, help="background busy processes (default 1)")
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per round")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "stress.json"))
    args = ap.parse_args()

    stop = mp.Event()
    burners = [mp.Process(target=_burn, args=(stop,), daemon=True) for _ in range(args.load)]
    for b in burners:
        b.start()
    tally: dict[str, dict] = {}
    rounds = []
    t0 = time.time()
    try:
        for k in range(args.rounds):
            t = time.time()
            res = _round(args.tests, args.workers, args.timeout)
            for name, r in res.items():
                e = tally.setdefault(name, {"passed": 0, "failed": 0, "skipped": 0, "timeout": 0, "error": 0,
                                            "first_failure": None, "seconds": []})
                e[r["outcome"]] += 1
                e["seconds"].append(round(r.get("seconds", 0.0), 2))
                if r["outcome"] not in ("passed", "skipped") and e["first_failure"] is None:
                    e["first_failure"] = f"round {k}: {r['message']}"
            bad = sum(r["outcome"] not in ("passed", "skipped") for r in res.values())
            rounds.append({"round": k, "seconds": round(time.time() - t, 1), "tests": len(res), "not_passed": bad})
            _write(args, tally, rounds, t0)  # results so far: a long run stopped early still reports
            print(f"round {k + 1}/{args.rounds}: {len(res)} tests, {bad} not passed, {time.time() - t:.0f} s",
                  flush=True)
    finally:
        stop.set()
        for b in burners:
            b.join(timeout=5)
    out = _write(args, tally, rounds, t0)
    print(f"{sum(e['passed'] + e['skipped'] == len(rounds) for e in tally.values())}/{len(tally)} tests passed "
          f"every one of {len(rounds)} rounds; {args.out}")


if __name__ == "__main__":
    main()
