"""A seeded slice of bench/fuzz.py (the full run: `python bench/fuzz.py`, results in
bench/results/fuzz.json): every reader gets mutated inputs (truncated, bit-flipped,
wrong dtypes/shapes, huge declared sizes, NaN/Inf, empty, folders/FIFOs/symlinks in place
of files, odd names) and each case must end in a one-line DshgsError naming the file and
the fix, or a correct result: never a traceback, a hang, a silently wrong result or a
half-written artifact. Cases run in a worker process under a watchdog, as in the bench."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _load(name):
    sys.path.insert(0, str(REPO / "bench"))
    spec = importlib.util.spec_from_file_location(f"dshgs_{name}", REPO / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


fuzz = _load("fuzz")
targets = _load("fuzz_targets")


@pytest.fixture(scope="module")
def slice_results():
    # 7 cases per target, mutators taken with a stride so the slice is not all byte edits
    cases = fuzz.plan_cases(list(targets.TARGETS.values()), 7, seed=7, stride=5)
    return fuzz.run_cases(cases, timeout=30.0)


def test_seeded_slice_has_no_traceback_hang_or_half_written_artifact(slice_results):
    bad = [f"{r['target']}:{r['mutator']}:{r['seed']} {r['outcome']}: {r.get('message', '')[:150]} "
           f"{r.get('why', '')[:150]}" for r in slice_results if r["outcome"] not in ("ok", "error")]
    assert not bad, "replay with python bench/fuzz.py --replay TARGET:MUTATOR:SEED\n" + "\n".join(bad)


def test_slice_covers_every_reader_with_both_outcomes(slice_results):
    seen = {r["target"] for r in slice_results}
    assert seen == set(targets.TARGETS)
    outcomes = {r["outcome"] for r in slice_results}
    assert {"ok", "error"} <= outcomes  # the mutations are neither all harmless nor all fatal


def test_the_watchdog_reports_a_hang_and_goes_on():
    """A case that blocks (a reader opening a FIFO would) is killed and counted as a hang;
    the next case runs in a fresh worker."""
    cases = [{"target": "_sleep", "mutator": "none", "seed": 0}, {"target": "image", "mutator": "empty", "seed": 1}]
    res = fuzz.run_cases(cases, timeout=3.0, env={"DSHGS_FUZZ_TEST_SLEEP": "1"})
    assert [r["outcome"] for r in res] == ["hang", "error"], res


def test_error_rule_needs_one_line_the_file_and_a_fix():
    names = {"a.png"}
    assert fuzz.classify_error("image /x/a.png is empty; re-export it", names) == ("error", "")
    assert fuzz.classify_error("image /x/b.png is empty; re-export it", names)[0] == "unclear_error"
    assert fuzz.classify_error("image /x/a.png is bad", names)[0] == "unclear_error"
    assert fuzz.classify_error("a.png\nre-export", names)[0] == "unclear_error"
    assert fuzz.classify_error("05_static failed: KeyError: 'x' (traceback in e.txt)", names)[0] == "traceback"
