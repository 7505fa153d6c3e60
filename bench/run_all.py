"""`make bench`: run every bench/bench_*.py and bench/eval_*.py, then write the one table of
speed against error, bench/results/README.md.

    .venv/bin/python bench/run_all.py [--only NAME ...] [--skip NAME ...] [--timeout S]
                                      [--table-only] [--bench-dir DIR] [--results DIR]

Each script runs as its own subprocess (with the interpreter running this file, from the
repository root) under a timeout; a failure or a timeout is recorded and the next script
runs. A script may set its own limit with a top-level line `BENCH_TIMEOUT_S = 3600`.
Afterwards every results/*.json is read: rows come from its top-level "table_rows"
(the convention in bench/README.md); a file without them is listed by its numeric fields.
Lists of repeated measurements are reduced to their median (the machine is shared and
noisy). --table-only rewrites README.md from the JSON already there without running
anything. Also writes results/run_all.json (per script: status, seconds, peak RSS, log tail).
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import platform
import re
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_TIMEOUT_S = float(os.environ.get("DSHGS_BENCH_TIMEOUT", 1800))
RUN_RECORD = "run_all.json"
ROW_KEYS = ("stage", "backend", "case", "seconds", "peak_mb", "metric", "value", "notes")
FALLBACK_ROWS_PER_FILE = 12
LOG_TAIL = 2000


# --------------------------------------------------------------------------- machine
def machine_info() -> dict:
    """nproc, CPU model, memory, GPU (nvidia-smi, if any), OS and load, for the table's header."""
    info = {"host": socket.gethostname(), "nproc": os.cpu_count(),
            "usable_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "cpu_model": None, "mem_gib": None, "gpu": None, "os": platform.platform(),
            "python": platform.python_version(), "load_avg": None}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                info["cpu_model"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                info["mem_gib"] = round(int(line.split()[1]) / 2**20, 1)
                break
    except (OSError, ValueError):
        pass
    if shutil.which("nvidia-smi"):
        try:
            out = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total", "--format=csv,noheader"],
                                 capture_output=True, text=True, timeout=20)
            gpus = [g.strip() for g in out.stdout.splitlines() if g.strip()]
            info["gpu"] = "; ".join(gpus) or None
        except (OSError, subprocess.SubprocessError):
            pass
    try:
        info["load_avg"] = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        pass
    return info


def machine_line(m: dict) -> str:
    cpus = f"{m.get('nproc')} CPUs" + (f" ({m['usable_cpus']} usable)" if m.get("usable_cpus") not in (None, m.get("nproc")) else "")
    parts = [f"{m.get('host')}", cpus, m.get("cpu_model") or "unknown CPU model",
             f"{m.get('mem_gib')} GiB RAM" if m.get("mem_gib") else None,
             f"GPU {m['gpu']}" if m.get("gpu") else "no GPU", m.get("os"),
             f"load average {'/'.join(map(str, m['load_avg']))} at start" if m.get("load_avg") else None]
    return ", ".join(p for p in parts if p)


# --------------------------------------------------------------------------- running
def discover(bench_dir: Path, only: list[str], skip: list[str]) -> list[Path]:
    scripts = sorted(set(bench_dir.glob("bench_*.py")) | set(bench_dir.glob("eval_*.py")))
    if only:
        scripts = [s for s in scripts if any(o in s.stem for o in only)]
    return [s for s in scripts if not any(k in s.stem for k in skip)]


def script_timeout(script: Path, default: float) -> float:
    m = re.search(r"^BENCH_TIMEOUT_S\s*=\s*([0-9.]+)", script.read_text(errors="replace"), re.M)
    return float(m.group(1)) if m else default


def _snapshot(results: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in results.glob("*.json")} if results.is_dir() else {}


def run_script(script: Path, timeout: float, results: Path, log_dir: Path, cwd: Path) -> dict:
    """Run one script; returns its record (status ok|failed|timeout, rc, seconds, peak RSS)."""
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"{script.stem}.log"
    before = _snapshot(results)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    started = time.time()
    print(f"bench: {script.name} (timeout {timeout:.0f} s) ...", flush=True)
    with open(log_path, "w") as log:
        # own session, so a timeout can stop the script's children too
        proc = subprocess.Popen([sys.executable, str(script)], cwd=cwd, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        status, usage, timed_out = _wait(proc, started + timeout)
    seconds = time.time() - started
    rc = os.waitstatus_to_exitcode(status)
    proc.returncode = rc
    after = _snapshot(results)
    written = sorted(n for n, t in after.items() if before.get(n) != t and n != RUN_RECORD)
    tail = log_path.read_text(errors="replace")[-LOG_TAIL:]
    state = "timeout" if timed_out else ("ok" if rc == 0 else "failed")
    print(f"bench: {script.name}: {state} in {seconds:.1f} s" + (f" (rc {rc}); log {log_path}" if state != "ok" else ""),
          flush=True)
    return {"script": script.name, "status": state, "rc": rc, "seconds": round(seconds, 2),
            "timeout_s": timeout, "peak_rss_mb": round(usage.ru_maxrss / 1024, 1) if usage else None,
            "started": dt.datetime.fromtimestamp(started).isoformat(timespec="seconds"),
            "results_written": written, "log": str(log_path),
            "log_tail": tail if state != "ok" else ""}


def _wait(proc: subprocess.Popen, deadline: float):
    """(wait status, rusage, timed out): wait4 polling, so the child's own peak RSS is known."""
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            return status, usage, False
        if time.time() > deadline:
            break
        time.sleep(0.1)
    for sig, grace in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 30.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass
        end = time.time() + grace
        while time.time() < end:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                return status, usage, True
            time.sleep(0.1)
    _, status, usage = os.wait4(proc.pid, 0)
    return status, usage, True


# --------------------------------------------------------------------------- table
def _median(v):
    """(median, n) of a number or a list of numbers (None entries dropped); (None, 0) if none."""
    if isinstance(v, bool):
        return None, 0
    if isinstance(v, (int, float)):
        return v, 1
    if isinstance(v, list):
        nums = [x for x in v if isinstance(x, (int, float)) and not isinstance(x, bool)]
        if nums:
            return statistics.median(nums), len(nums)
    return None, 0


def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        if v != 0 and (abs(v) < 10 ** -digits or abs(v) >= 1e5):
            return f"{v:.{digits}g}"
        text = f"{v:.{digits}f}"
        return text.rstrip("0").rstrip(".") if "." in text else text  # 12.300 -> 12.3, 2.000 -> 2
    return str(v)


def _cell(s) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def rows_of(name: str, data) -> tuple[list[dict], list[tuple[str, object]]]:
    """(table rows, fallback numeric fields) of one results file."""
    if isinstance(data, dict) and isinstance(data.get("table_rows"), list):
        rows = []
        for r in data["table_rows"]:
            if not isinstance(r, dict):
                continue
            row = {k: r.get(k) for k in ROW_KEYS}
            notes = [str(row["notes"])] if row.get("notes") not in (None, "") else []
            for k in ("seconds", "peak_mb", "value"):
                row[k], n = _median(r.get(k))
                if n > 1:
                    notes.append(f"{k}: median of {n}")
            if isinstance(r.get("repeats"), int) and r["repeats"] > 1 and not any("median" in x for x in notes):
                notes.append(f"median of {r['repeats']}")
            if r.get("device"):
                notes.append(str(r["device"]))
            row["notes"] = "; ".join(notes)
            row["source"] = name
            rows.append(row)
        return rows, []
    return [], numeric_fields(data)


def numeric_fields(data, prefix: str = "", depth: int = 4) -> list[tuple[str, object]]:
    """Dotted names and values of the numeric leaves of nested dicts (lists are skipped)."""
    out = []
    if not isinstance(data, dict) or depth == 0:
        return out
    for k, v in data.items():
        name = f"{prefix}{k}"
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out.append((name, v))
        elif isinstance(v, dict):
            out += numeric_fields(v, name + ".", depth - 1)
    return out


def _stage_order(stage) -> tuple:
    s = str(stage or "")
    m = re.match(r"(\d+)", s)
    return (int(m.group(1)) if m else 99, s)


def collect(results: Path) -> tuple[list[dict], dict[str, list], dict[str, dict]]:
    """All rows, fallback fields by file, and per-file meta (date/machine if the file says)."""
    rows, fallback, meta = [], {}, {}
    for f in sorted(results.glob("*.json")):
        if f.name == RUN_RECORD:
            continue
        try:
            data = json.loads(f.read_text())
        except (OSError, ValueError) as e:
            fallback[f.name] = [("unreadable", f"{type(e).__name__}: {e}")]
            continue
        r, fb = rows_of(f.name, data)
        rows += r
        if not r:
            fallback[f.name] = fb
        m = {"mtime": dt.datetime.fromtimestamp(f.stat().st_mtime).isoformat(timespec="seconds")}
        if isinstance(data, dict):
            for k in ("date", "measured", "machine", "host", "device"):
                if isinstance(data.get(k), (str, int, float)):
                    m[k] = data[k]
                elif isinstance(data.get(k), dict):
                    m[k] = machine_line(data[k]) if "nproc" in data[k] else json.dumps(data[k])[:120]
        meta[f.name] = m
    rows.sort(key=lambda r: (_stage_order(r["stage"]), str(r["backend"]), str(r["case"]), str(r["metric"])))
    return rows, fallback, meta


def hybrid_vs_all4d(rows: list[dict]) -> list[str]:
    """Markdown lines comparing the 'hybrid' and 'all4d' backends per case and metric."""
    pick = {}
    for r in rows:
        b = str(r.get("backend") or "").lower()
        if b in ("hybrid", "all4d"):
            pick.setdefault((str(r.get("case")), str(r.get("metric"))), {})[b] = r
    pairs = {k: v for k, v in pick.items() if len(v) == 2}
    if not pairs:
        have = sorted({str(r.get("backend")) for r in rows if str(r.get("backend") or "").lower() in ("hybrid", "all4d")})
        return [f"No case has both a `hybrid` and an `all4d` row yet (found: {', '.join(have) or 'none'}); "
                "bench/bench_dynamic.py writes them."]
    lines = ["| case | metric | hybrid value | all4d value | hybrid s | all4d s | speed-up | hybrid MB | all4d MB |",
             "|---|---|---|---|---|---|---|---|---|"]
    for (case, metric), v in sorted(pairs.items()):
        h, a = v["hybrid"], v["all4d"]
        speed = (a["seconds"] / h["seconds"]) if isinstance(h["seconds"], (int, float)) and h["seconds"] and \
            isinstance(a["seconds"], (int, float)) else None
        lines.append(f"| {_cell(case)} | {_cell(metric)} | {_fmt(h['value'])} | {_fmt(a['value'])} | "
                     f"{_fmt(h['seconds'])} | {_fmt(a['seconds'])} | {_fmt(speed, 2) + 'x' if speed else '–'} | "
                     f"{_fmt(h['peak_mb'], 0)} | {_fmt(a['peak_mb'], 0)} |")
    return lines


def _read_record(results: Path) -> list[dict]:
    try:
        runs = json.loads((results / RUN_RECORD).read_text()).get("runs", [])
        return [r for r in runs if isinstance(r, dict) and "script" in r]
    except (OSError, ValueError, AttributeError):
        return []


def write_readme(results: Path, machine: dict, runs: list[dict], generated: str, ran_now: bool) -> Path:
    """results/README.md from the JSON files; `runs`: script records (this_run marks the ones
    run by this invocation)."""
    rows, fallback, meta = collect(results)
    by_file = {}
    for rec in runs:
        for n in rec.get("results_written", []):
            by_file[n] = rec
    L = ["# Benchmark results", "",
         f"Generated by `make bench` (bench/run_all.py) on **{generated}**, on **{machine_line(machine)}**.",
         "" if ran_now else "No script ran in this invocation (`--table-only`): the table is rebuilt from "
                            "the JSON files already here; see *Sources* for when each was measured.",
         "",
         "Timings come from a shared machine and are noisy: where a script repeats a measurement, the "
         "table quotes the median (the notes say of how many). Time and memory never decide a test.",
         "Row convention (`table_rows` in each results JSON): bench/README.md.", "",
         "## Speed against error", ""]
    if rows:
        L += ["| stage | backend | case | time (s) | peak mem (MB) | error measure | value | notes | source |",
              "|---|---|---|---:|---:|---|---:|---|---|"]
        for r in rows:
            L.append(f"| {_cell(r['stage'] or '–')} | {_cell(r['backend'] or '–')} | {_cell(r['case'] or '–')} | "
                     f"{_fmt(r['seconds'])} | {_fmt(r['peak_mb'], 0)} | {_cell(r['metric'] or '–')} | "
                     f"{_fmt(r['value'], 4)} | {_cell(r['notes'] or '')} | {_cell(r['source'])} |")
    else:
        L.append("No results file has `table_rows` yet.")
    L += ["", "## Hybrid against all4d (06_dynamic)", ""] + hybrid_vs_all4d(rows)
    if fallback:
        L += ["", "## Other results (files without `table_rows`: their numeric fields)", "",
              "| file | field | value |", "|---|---|---:|"]
        for name, fields in fallback.items():
            for k, v in fields[:FALLBACK_ROWS_PER_FILE]:
                L.append(f"| {_cell(name)} | {_cell(k)} | {_cell(_fmt(v, 4))} |")
            if len(fields) > FALLBACK_ROWS_PER_FILE:
                L.append(f"| {_cell(name)} | ({len(fields) - FALLBACK_ROWS_PER_FILE} more fields) | |")
            if not fields:
                L.append(f"| {_cell(name)} | (no numeric fields) | |")
    L += ["", "## Runs", ""]
    if runs:
        L += ["| script | status | started | wall s | peak RSS (MB) | results written |",
              "|---|---|---|---:|---:|---|"]
        for rec in runs:
            L.append(f"| {_cell(rec['script'])} | {rec['status']}" + (f" (rc {rec['rc']})" if rec["status"] != "ok" else "")
                     + f" | {rec.get('started', '')}{'' if rec.get('this_run') else ' (earlier run)'}"
                     f" | {_fmt(rec['seconds'], 1)} | {_fmt(rec['peak_rss_mb'], 0)} | "
                     f"{_cell(', '.join(rec['results_written']) or '–')} |")
    else:
        L.append("No script has been run by bench/run_all.py yet.")
    L += ["", "## Sources", "", "| file | measured | script or machine |", "|---|---|---|"]
    for name, m in meta.items():
        rec = by_file.get(name)
        when = (rec["started"] + (" (this run)" if rec.get("this_run") else "")) if rec else str(m.get("date") or m.get("measured") or m["mtime"] + " (file time)")
        who = rec["script"] if rec else str(m.get("machine") or m.get("host") or "")
        L.append(f"| {_cell(name)} | {_cell(when)} | {_cell(who)} |")
    path = results / "README.md"
    tmp = path.with_name(".README.md.tmp")
    tmp.write_text("\n".join(L) + "\n")
    tmp.replace(path)
    return path


# --------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=[], help="run only scripts whose name contains one of these")
    ap.add_argument("--skip", nargs="*", default=[], help="skip scripts whose name contains one of these")
    ap.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S,
                    help=f"seconds per script unless it sets BENCH_TIMEOUT_S (default {DEFAULT_TIMEOUT_S:.0f}; "
                         "env DSHGS_BENCH_TIMEOUT)")
    ap.add_argument("--table-only", action="store_true", help="only rewrite results/README.md from the JSON")
    ap.add_argument("--bench-dir", type=Path, default=ROOT / "bench")
    ap.add_argument("--results", type=Path, default=None, help="results folder (default BENCH_DIR/results)")
    ap.add_argument("--logs", type=Path, default=Path(tempfile.gettempdir()) / "dshgs-bench-logs")
    a = ap.parse_args(argv)
    results = a.results or a.bench_dir / "results"
    results.mkdir(parents=True, exist_ok=True)
    machine = machine_info()
    generated = dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    previous = _read_record(results)
    runs = []
    if not a.table_only:
        scripts = discover(a.bench_dir, a.only, a.skip)
        if not scripts:
            print(f"bench: no bench_*.py or eval_*.py in {a.bench_dir}", flush=True)
        for s in scripts:
            runs.append(run_script(s, script_timeout(s, a.timeout), results, a.logs, cwd=a.bench_dir.parent))
    # scripts not run this time keep their last record (--only, --table-only)
    merged = {r["script"]: dict(r, this_run=False) for r in previous}
    merged.update({r["script"]: dict(r, this_run=True) for r in runs})
    history = [merged[k] for k in sorted(merged)]
    if runs:
        (results / RUN_RECORD).write_text(json.dumps(
            {"generated": generated, "machine": machine, "runs": history}, indent=1) + "\n")
    path = write_readme(results, machine, history, generated, ran_now=bool(runs))
    failed = [r["script"] for r in runs if r["status"] != "ok"]
    print(f"bench: table in {path}" + (f"; failed: {', '.join(failed)}" if failed else ""), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
