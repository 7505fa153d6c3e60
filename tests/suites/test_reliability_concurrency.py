"""Concurrency: two `dshgs run` of the same dataset started together compute every key once
and end with the same result; `dshgs status` during a run tells the truth (the locked
stage is "running now", a crashed run's leftovers are not)."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from reliability_helpers import PIPELINE, TOY, check_store, cli, complete_artifacts


def _popen(args, env=None):
    return subprocess.Popen([sys.executable, "-m", "dshgs.cli", *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _executions(output: str) -> list[str]:
    """Stage names this process computed (the runner logs `dshgs.NAME: running (...)`)."""
    return re.findall(r"dshgs\.(\S+): running \(", output)


@pytest.fixture(scope="module")
def tripod(tmp_path_factory):
    from dshgs.synth import generate

    return generate("tripod", tmp_path_factory.mktemp("scene") / "tripod", frames=5, size=(64, 36), progress=False)


def test_two_runs_of_the_real_pipeline_compute_every_key_once(tmp_path, tripod):
    art = tmp_path / "art"
    args = ["run", tripod, "--name", "same", "--config", PIPELINE, "--artifacts", art, "--until", "03_classify",
            "--no-progress", "--device", "cpu"]
    a, b = _popen(args), _popen(args)
    outs = [p.communicate(timeout=600)[0] for p in (a, b)]
    assert a.returncode == 0 and b.returncode == 0, outs
    runs = _executions(outs[0]) + _executions(outs[1])
    assert sorted(runs) == ["01_sam2", "02_roma", "03_classify", "source"], runs  # each once, in one of them
    arts = complete_artifacts(art)
    assert sorted(k[1] for k in arts) == ["00_source", "01_sam2", "02_roma", "03_classify"]  # one key each
    assert check_store(art) == []
    # both end with the same table of keys, all cached
    row = re.compile(r"^(source|0\d_\S+)\s+[0-9a-f]{16}\s")
    tables = [sorted(line.split()[:3] for line in o.splitlines() if row.match(line)) for o in outs]
    assert tables[0] == tables[1] and len(tables[0]) >= 4, tables
    for row in tables[0]:
        if row[0] in ("source", "01_sam2", "02_roma", "03_classify"):
            assert row[2] == "cached", row
    # the one that waited says why
    assert any("another process is computing" in o or "computed by another process meanwhile" in o
               or "cached" in o for o in outs)


def _wait_for(cond, timeout=120, what=""):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return
        time.sleep(0.05)
    pytest.fail(f"timed out waiting for {what}")


def _status_rows(capsys, frames, art, *extra) -> dict[str, str]:
    rc, out, lines = cli(capsys, "status", frames, "--name", "toy", "--config", TOY, "--artifacts", art, *extra)
    assert rc == 0, lines
    return {line.split()[0]: line for line in out.splitlines() if re.match(r"^(source|0\d_)", line)}


def test_status_during_a_run_says_running_now_for_the_locked_stage(tmp_path, tiny_frames, capsys):
    from dshgs.pipeline import Store

    art = tmp_path / "art"
    sets = ["--set", "count.sleep=4"]
    proc = _popen(["run", tiny_frames, "--name", "toy", "--config", TOY, "--artifacts", art, "--no-progress",
                   "--device", "cpu", *sets])
    try:
        store = Store(art)
        stage_dir = art / "toy" / "01_count"
        _wait_for(lambda: any(store.is_locked("toy", "01_count", p.name[len(".lock-"):])
                              for p in stage_dir.glob(".lock-*")) if stage_dir.is_dir() else False,
                  what="01_count to take its lock")
        rows = _status_rows(capsys, tiny_frames, art, *sets)
        assert "cached" in rows["source"], rows
        assert "running now" in rows["01_count"], rows
        assert "no artifact yet" in rows["02_double"] and "running now" not in rows["02_double"], rows
    finally:
        out = proc.communicate(timeout=300)[0]
    assert proc.returncode == 0, out
    rows = _status_rows(capsys, tiny_frames, art, *sets)
    assert all("cached" in r and "running now" not in r for r in rows.values()), rows


def test_status_after_a_crash_does_not_claim_running(tmp_path, tiny_frames, capsys):
    """A SIGKILLed run leaves a work folder and a lock file but holds no lock: status must
    say the stage has no artifact, not that it is running."""
    art = tmp_path / "art"
    sets = ["--set", "count.sleep=30"]
    proc = _popen(["run", tiny_frames, "--name", "toy", "--config", TOY, "--artifacts", art, "--no-progress",
                   "--device", "cpu", *sets])
    _wait_for(lambda: bool(list((art / "toy" / "01_count").glob(".work-*/log.txt"))), what="01_count to start")
    rows = _status_rows(capsys, tiny_frames, art, *sets)
    assert "running now" in rows["01_count"], rows
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert list((art / "toy" / "01_count").glob(".work-*")) and list((art / "toy" / "01_count").glob(".lock-*"))
    rows = _status_rows(capsys, tiny_frames, art, *sets)
    assert "running now" not in rows["01_count"] and "no artifact yet" in rows["01_count"], rows
    # and a status by NAME works right after the crash (latest.json was written when the run started)
    rows_by_name = _status_rows(capsys, "toy", art)
    assert "01_count" in rows_by_name


def test_concurrent_runs_with_different_params_share_the_unchanged_stages(tmp_path, tiny_frames):
    """Two runs that differ only in 03_slow: they share source/01/02 (computed once) and each
    computes its own 03_slow key."""
    art = tmp_path / "art"
    log = tmp_path / "toy.log"
    env = dict(os.environ, TOY_LOG=str(log))
    base = ["run", tiny_frames, "--name", "toy", "--config", TOY, "--artifacts", art, "--no-progress",
            "--device", "cpu", "--set", "count.sleep=1"]
    a, b = _popen(base + ["--set", "slow.steps=3"], env), _popen(base + ["--set", "slow.steps=4"], env)
    outs = [p.communicate(timeout=300)[0] for p in (a, b)]
    assert a.returncode == 0 and b.returncode == 0, outs
    ran = sorted(line.split()[0] for line in log.read_text().splitlines())
    assert ran == ["01_count", "02_double", "03_slow", "03_slow"], ran
    results = sorted(json.loads((art / "toy" / "03_slow" / k / "result.json").read_text())["sum"]
                     for (_, s, k) in complete_artifacts(art) if s == "03_slow")
    assert results == [6 * (1 + 2 + 3), 6 * (1 + 2 + 3 + 4)]
    assert check_store(art) == []


def test_a_waiting_run_takes_over_when_the_lock_holder_is_killed(tmp_path, tiny_frames):
    """B waits on A's lock; A is SIGKILLed mid-stage: the kernel drops A's flock, B computes
    the stage itself (from A's checkpoint where there is one) and finishes correctly."""
    art = tmp_path / "art"
    args = ["run", tiny_frames, "--name", "toy", "--config", TOY, "--artifacts", art, "--no-progress",
            "--device", "cpu", "--set", "slow.steps=30", "--set", "slow.sleep=0.1"]
    a = _popen(args)
    ckpt = art / "toy" / "03_slow"
    _wait_for(lambda: bool(list(ckpt.glob(".work-*/.checkpoint/ckpt.pt"))), what="03_slow to checkpoint")
    b = _popen(args)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(b.stdout), daemon=True)
    reader.start()
    _wait_for(lambda: any("another process is computing" in ln for ln in lines), what="B to wait on the lock")
    a.send_signal(signal.SIGKILL)
    a.wait()
    b.wait(timeout=300)
    reader.join(10)
    out = "".join(lines)
    assert b.returncode == 0, out
    assert "resuming from checkpoint" in out, out
    res = [json.loads((art / "toy" / "03_slow" / k / "result.json").read_text())
           for (_, s, k) in complete_artifacts(art) if s == "03_slow"]
    assert len(res) == 1 and res[0]["sum"] == 6 * sum(range(1, 31)) and res[0]["resumed_from"] > 0
    assert check_store(art) == []
