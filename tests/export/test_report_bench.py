"""bench/run_all.py (`make bench`) on a folder of tiny fake benchmark scripts: every
bench_*/eval_* script runs, a failure and a timeout are recorded and the rest continue,
repeated measurements become medians, files without table_rows are listed by their
numeric fields, and hybrid is set against all4d."""
import importlib.util
import json
import re
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def load_run_all():
    spec = importlib.util.spec_from_file_location("bench_run_all", REPO / "bench" / "run_all.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_run_all"] = mod
    spec.loader.exec_module(mod)
    return mod


run_all = load_run_all()

SCRIPTS = {
    "bench_good.py": '''
        import json, pathlib
        rows = [
            {"stage": "05_static", "backend": "cpu", "case": "courtyard", "seconds": [3.0, 1.0, 2.0, 100.0, 2.5],
             "peak_mb": 512.4, "metric": "psnr", "value": [30.0, 31.0, 29.0], "notes": "256x144"},
            {"stage": "01_sam2", "backend": "classical", "case": "davis", "seconds": 12.25, "peak_mb": 900,
             "metric": "J", "value": 0.41},
            {"stage": "06_dynamic", "backend": "hybrid", "case": "courtyard", "seconds": 10.0, "peak_mb": 700,
             "metric": "psnr", "value": 29.5},
            {"stage": "06_dynamic", "backend": "all4d", "case": "courtyard", "seconds": 40.0, "peak_mb": 1400,
             "metric": "psnr", "value": 27.25},
        ]
        pathlib.Path("bench/results/good.json").write_text(json.dumps({"table_rows": rows, "other": 1}))
    ''',
    "eval_plain.py": '''
        import json, pathlib
        pathlib.Path("bench/results/plain.json").write_text(json.dumps(
            {"frames": 40, "scenes": {"courtyard": {"wall_s": 19.5, "name": "x"}}, "flag": True, "list": [1, 2]}))
    ''',
    "bench_broken.py": '''
        raise SystemExit("FAKE-BROKEN: no data here")
    ''',
    "bench_slow.py": '''
        BENCH_TIMEOUT_S = 1.5
        import time
        time.sleep(60)
    ''',
    "helper_not_a_bench.py": '''
        raise SystemExit("must not run")
    ''',
}


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    root = tmp_path_factory.mktemp("benchrepo")
    bench = root / "bench"
    (bench / "results").mkdir(parents=True)
    for name, code in SCRIPTS.items():
        (bench / name).write_text(textwrap.dedent(code))
    (bench / "results" / "old.json").write_text(json.dumps({"date": "2020-01-02", "x": 1.5}))
    rc = run_all.main(["--bench-dir", str(bench), "--timeout", "30", "--logs", str(root / "logs")])
    return rc, bench / "results", root


def table_rows(md: str, section: str) -> list[list[str]]:
    part = md.split(f"## {section}", 1)[1].split("\n## ", 1)[0]
    return [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in part.splitlines()
            if ln.startswith("|") and not ln.startswith("|---")][1:]


def test_every_script_runs_and_failures_are_recorded(ran):
    rc, results, root = ran
    assert rc == 1  # a script failed: make bench says so after writing the table
    rec = json.loads((results / "run_all.json").read_text())
    by = {r["script"]: r for r in rec["runs"]}
    assert set(by) == {"bench_broken.py", "bench_good.py", "bench_slow.py", "eval_plain.py"}
    assert by["bench_good.py"]["status"] == "ok" and by["bench_good.py"]["results_written"] == ["good.json"]
    assert by["bench_broken.py"]["status"] == "failed" and by["bench_broken.py"]["rc"] == 1
    assert "FAKE-BROKEN" in by["bench_broken.py"]["log_tail"]
    assert by["bench_slow.py"]["status"] == "timeout" and by["bench_slow.py"]["timeout_s"] == 1.5
    assert by["bench_slow.py"]["seconds"] < 20
    assert by["bench_good.py"]["peak_rss_mb"] > 1
    assert rec["machine"]["nproc"] >= 1


def test_table_has_medians_fallbacks_and_the_machine(ran):
    rc, results, root = ran
    md = (results / "README.md").read_text()
    m = run_all.machine_info()
    assert f"{m['nproc']} CPUs" in md and (m["cpu_model"] or "unknown CPU model") in md
    assert re.search(r"on \*\*\d{4}-\d\d-\d\d \d\d:\d\d", md)
    rows = table_rows(md, "Speed against error")
    assert [r[0] for r in rows] == ["01_sam2", "05_static", "06_dynamic", "06_dynamic"]  # stage order
    static = rows[1]
    assert static[:7] == ["05_static", "cpu", "courtyard", "2.5", "512", "psnr", "30"]  # medians
    assert "seconds: median of 5" in static[7] and "value: median of 3" in static[7] and "256x144" in static[7]
    assert static[8] == "good.json"
    assert rows[0][3:7] == ["12.25", "900", "J", "0.41"]
    h = table_rows(md, "Hybrid against all4d (06_dynamic)")
    assert h == [["courtyard", "psnr", "29.5", "27.25", "10", "40", "4x", "700", "1400"]]
    other = table_rows(md, "Other results")
    assert ["plain.json", "frames", "40"] in other and ["plain.json", "scenes.courtyard.wall_s", "19.5"] in other
    assert ["old.json", "x", "1.5"] in other
    assert not any(r[1] in ("flag", "list", "scenes.courtyard.name") for r in other)
    runs = table_rows(md, "Runs")
    assert [r[0] for r in runs] == ["bench_broken.py", "bench_good.py", "bench_slow.py", "eval_plain.py"]
    assert runs[0][1] == "failed (rc 1)" and runs[1][1] == "ok" and runs[2][1].startswith("timeout")
    assert not any("earlier run" in r[2] for r in runs)
    sources = {r[0]: r for r in table_rows(md, "Sources")}
    assert sources["good.json"][1].endswith("(this run)") and sources["good.json"][2] == "bench_good.py"
    assert sources["old.json"][1] == "2020-01-02"


def test_table_only_rewrites_without_running(ran, capsys):
    rc, results, root = ran
    before = (results / "run_all.json").read_text()
    assert run_all.main(["--bench-dir", str(root / "bench"), "--table-only"]) == 0
    assert (results / "run_all.json").read_text() == before
    md = (results / "README.md").read_text()
    assert "No script ran in this invocation (`--table-only`)" in md
    assert "bench: bench_good.py" not in capsys.readouterr().out
    runs = table_rows(md, "Runs")  # the last recorded runs are still listed, marked as earlier
    assert len(runs) == 4 and all(r[2].endswith("(earlier run)") for r in runs)
    assert table_rows(md, "Sources")[0][2] == "bench_good.py"


def test_only_keeps_the_other_records(ran):
    rc, results, root = ran
    assert run_all.main(["--bench-dir", str(root / "bench"), "--only", "good", "--logs", str(root / "logs")]) == 0
    rec = {r["script"]: r for r in json.loads((results / "run_all.json").read_text())["runs"]}
    assert set(rec) == {"bench_broken.py", "bench_good.py", "bench_slow.py", "eval_plain.py"}
    assert rec["bench_good.py"]["this_run"] and not rec["bench_slow.py"]["this_run"]
    assert rec["bench_slow.py"]["status"] == "timeout"


def test_hybrid_without_all4d_says_so():
    lines = run_all.hybrid_vs_all4d([{"backend": "hybrid", "case": "c", "metric": "psnr", "seconds": 1,
                                      "peak_mb": 1, "value": 1}])
    assert len(lines) == 1 and "found: hybrid" in lines[0]
