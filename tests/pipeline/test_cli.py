"""The `dshgs` command line: help a newcomer can follow, and one-line errors."""
import subprocess
import sys
from pathlib import Path

TOY = Path(__file__).resolve().parents[1] / "fixtures" / "toy" / "pipeline.yaml"


def dshgs(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "dshgs.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


def test_help_lists_every_command():
    r = dshgs("--help")
    assert r.returncode == 0
    for cmd in ("run", "status", "export", "eval", "synth", "submit"):
        assert cmd in r.stdout
    r = dshgs("run", "--help")
    assert r.returncode == 0 and "--dry-run" in r.stdout and "--set" in r.stdout


def _one_line_error(r, *needles):
    assert r.returncode == 1, r.stdout + r.stderr
    lines = [line for line in r.stderr.splitlines() if not line.startswith("[dshgs]")]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_errors_are_one_line(tmp_path, tiny_frames):
    art = tmp_path / "art"
    _one_line_error(dshgs("run", tmp_path / "nope", "--config", TOY, "--artifacts", art), "nope", "no such file")
    _one_line_error(dshgs("run", tiny_frames, "--config", TOY, "--artifacts", art, "--set", "count.bogus=1"),
                    "bogus", "scale")
    _one_line_error(dshgs("run", tiny_frames, "--config", TOY, "--artifacts", art, "--set", "count.scale=x"),
                    "count", "int")
    _one_line_error(dshgs("run", tiny_frames, "--config", TOY, "--artifacts", art, "--name", "../x"), "../x")
    _one_line_error(dshgs("run", tiny_frames, "--config", tmp_path / "none.yaml"), "none.yaml")
    _one_line_error(dshgs("synth", "bogus", "--out", tmp_path / "s"), "bogus")
    assert not art.exists()


def test_dry_run_then_status_by_name(tmp_path, tiny_frames):
    art = tmp_path / "art"
    r = dshgs("run", tiny_frames, "--name", "t", "--config", TOY, "--artifacts", art, "--dry-run")
    assert r.returncode == 0 and r.stdout.count("would run: no artifact yet") == 4, r.stdout
    assert not (art / "t").exists()
    r = dshgs("run", tiny_frames, "--name", "t", "--config", TOY, "--artifacts", art, "--until", "count")
    assert r.returncode == 0, r.stderr
    r = dshgs("status", "t", "--config", TOY, "--artifacts", art)
    assert r.returncode == 0, r.stderr
    rows = {line.split()[0]: line for line in r.stdout.splitlines()[3:]}
    assert "cached" in rows["01_count"] and "no artifact yet" in rows["03_slow"], r.stdout
