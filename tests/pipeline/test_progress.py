"""Signs of life off a terminal: LogProgress logs a line at least every 30 s or 10 %, with
step/total, the loop's loss/PSNR, rate and ETA; a non-tty `dshgs run` logs at least 3 such
lines from each of 05_static's and 06_dynamic's training loops."""
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import export_world as W
from dshgs.progress import LogProgress

REPO = Path(__file__).resolve().parents[2]


class Clock:
    def __init__(self, dt):
        self.t, self.dt = 0.0, dt

    def __call__(self):
        return self.t

    def tick(self):
        self.t += self.dt


def _run(n, dt, total, caplog, **kw):
    clock = Clock(dt)
    bar = LogProgress(range(n) if total else iter(range(n)), total=total, desc="loop", log=logging.getLogger("t.progress"), clock=clock,
                      min_s=0.0, **kw)
    with caplog.at_level(logging.INFO, logger="t.progress"):
        for i in bar:
            clock.tick()
            bar.set_postfix(loss=f"{1.0 / (i + 1):.4f}", psnr="20.00")
    return [r.getMessage() for r in caplog.records if r.name == "t.progress"]


def test_a_line_every_ten_percent_with_rate_and_eta(caplog):
    lines = _run(200, 0.5, 200, caplog)
    assert len(lines) == 10  # 20, 40, ..., 200: every 10 %, never 30 s apart (20 x 0.5 s = 10 s)
    first = lines[0]
    assert first.startswith("loop: 20/200 (10%) loss=0.0500 psnr=20.00 | 2.00 it/s, 10 s elapsed, ETA 1m 30s"), first
    assert lines[-1].startswith("loop: 200/200 (100%)") and "ETA" not in lines[-1]


def test_a_line_every_30_seconds_when_10_percent_is_longer(caplog):
    lines = _run(100, 2.0, 100, caplog)  # 10 % = 20 s < 30 s: 10 lines; now 5 s per item: 10 % = 50 s
    assert len(lines) == 10
    caplog.clear()
    lines = _run(100, 5.0, 100, caplog)
    steps = [int(re.match(r"loop: (\d+)/", ln).group(1)) for ln in lines]
    assert steps[:4] == [6, 10, 16, 20] and steps[-1] == 100  # 30 s after the last line, and each 10 %
    assert all(b - a <= 10 for a, b in zip([0] + steps, steps))


def test_unknown_total_logs_by_time_only(caplog):
    lines = _run(100, 1.0, None, caplog)
    assert [ln.split(" |")[0].split()[1] for ln in lines] == ["30", "60", "90"]


def test_quick_loops_stay_quiet(caplog):
    with caplog.at_level(logging.INFO, logger="t.quiet"):
        list(LogProgress(range(50), desc="quick", log=logging.getLogger("t.quiet"), min_s=2.0))
    assert not [r for r in caplog.records if r.name == "t.quiet"]


def test_non_tty_run_logs_progress_of_05_and_06(tmp_path):
    from dshgs.synth import generate

    scene = generate("courtyard", tmp_path / "scene", frames=6, size=(96, 54), seed=0, progress=False)
    pipe = W.write_pipeline(tmp_path / "pipe", scene)
    sets = [a for s in ("static.iterations=40", "static.eval_every=0", "static.checkpoint_every=0",
                        "dynamic.iterations=30", "dynamic.checkpoint_every=0") for a in ("--set", s)]
    env = dict(os.environ, DSHGS_PROGRESS_MIN_S="0")
    r = subprocess.run([sys.executable, "-m", "dshgs.cli", "run", str(scene), "--name", "p", "--config", str(pipe),
                        "--artifacts", str(tmp_path / "art"), *sets], capture_output=True, text=True,
                       timeout=600, cwd=REPO, env=env, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr[-3000:]
    pat = r"{}: (\d+)/(\d+) \(\d+%\) loss=[\d.]+ psnr=[\d.]+ .*\| [\d.]+ it/s, .* elapsed"
    for stage, total in (("05_static", 40), ("06_dynamic", 30)):
        hits = re.findall(pat.format(stage), r.stderr)
        assert len(hits) >= 3, (stage, r.stderr[-3000:])
        assert hits[-1] == (str(total), str(total))


def test_eta_follows_the_recent_rate_after_a_slow_start(caplog):
    class Slow(Clock):
        def tick(self):
            self.t += 100.0 if self.t == 0 else 1.0

    clock = Slow(0)
    bar = LogProgress(range(100), desc="loop", log=logging.getLogger("t.slow"), clock=clock, min_s=0.0)
    with caplog.at_level(logging.INFO, logger="t.slow"):
        for _ in bar:
            clock.tick()
    lines = [r.getMessage() for r in caplog.records if r.name == "t.slow"]
    assert lines[0].startswith("loop: 1/100 (1%) | 0.01 it/s, 1m 40s elapsed")  # 30 s passed: a line
    assert "loop: 10/100 (10%) | 1.00 it/s, 1m 49s elapsed, ETA 1m 30s" in lines[1]
