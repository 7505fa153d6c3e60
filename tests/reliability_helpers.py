"""Helpers shared by the reliability tests (test_bad_input, test_crash_harness,
test_hard_cases, test_reliability_*): the CLI in-process, one-line error checks, tiny
inputs, tmpfs mounts, and the store invariants of bench/crash_harness.py."""
from __future__ import annotations

import contextlib
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
PIPELINE = REPO / "pipeline.yaml"
TOY = REPO / "tests" / "fixtures" / "toy" / "pipeline.yaml"


def _load_harness():
    spec = importlib.util.spec_from_file_location("dshgs_crash_harness", REPO / "bench" / "crash_harness.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


harness = _load_harness()
check_store = harness.check_store            # problems of a store after a crash ([] = sound)
complete_artifacts = harness.complete_artifacts  # {(dataset, stage, key): manifest}


# --------------------------------------------------------------------------- the CLI

def cli(capsys, *args) -> tuple[int, str, list[str]]:
    """`dshgs ARGS` in-process: (exit code, stdout, stderr lines that are not log lines)."""
    from dshgs.cli import main

    capsys.readouterr()
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("[dshgs]")]
    return rc, out, lines


def cli_subprocess(*args, env=None, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dshgs.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, env=env)


def assert_one_line_error(res, *needles, cmd: str = "run") -> str:
    """The CLI failed with exit 1 and exactly one non-log stderr line, naming every needle."""
    rc, _, lines = res
    assert rc == 1, f"exit {rc}, stderr {lines}"
    assert len(lines) == 1, "expected one error line, got:\n" + "\n".join(lines)
    line = lines[0]
    assert line.startswith(f"dshgs {cmd}: error: "), line
    assert "Traceback" not in line
    for n in needles:
        assert str(n) in line, f"{n!r} not in: {line}"
    return line


def assert_no_complete_artifact(root: Path, stage: str | None = None) -> None:
    """No artifact under a key name (only dot-prefixed work folders may exist); with
    `stage`, only that stage is checked (earlier stages may have finished legitimately)."""
    arts = complete_artifacts(root)
    if stage is not None:
        arts = {k: v for k, v in arts.items() if k[1] == stage}
    assert not arts, f"complete artifacts were written: {sorted(arts)}"
    assert check_store(root) == []


# --------------------------------------------------------------------------- inputs

def write_frames(folder: Path, n: int = 3, shape=(24, 32, 3), dtype=np.uint8, seed: int = 0,
                 ext: str = ".png") -> tuple[Path, list[np.ndarray]]:
    """`n` random frames written with OpenCV (so channel order is BGR on disk); returns
    (folder, the arrays as written)."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    top = 65536 if dtype == np.uint16 else 256
    imgs = []
    for i in range(n):
        img = rng.integers(0, top, shape, dtype=dtype)
        assert cv2.imwrite(str(folder / f"{i:05d}{ext}"), img)
        imgs.append(img)
    return folder, imgs


def pipeline_copy(tmp: Path, edit=lambda text: text, source: Path = PIPELINE) -> Path:
    """A copy of `source` (pipeline.yaml) with its stages/ linked beside it, text edited."""
    d = tmp / "cfg"
    d.mkdir(exist_ok=True)
    if not (d / "stages").exists():
        os.symlink(source.parent / "stages", d / "stages")
    cfg = d / "pipeline.yaml"
    cfg.write_text(edit(source.read_text()))
    return cfg


def is_root() -> bool:
    return os.geteuid() == 0


@contextlib.contextmanager
def tmpfs(path: Path, size: str, readonly: bool = False):
    """Mount a tmpfs of `size` at `path` (root only); yields the path, or None when
    mounting is not possible here (not root, no mount binary, a container without
    CAP_SYS_ADMIN)."""
    path.mkdir(parents=True, exist_ok=True)
    if not is_root() or shutil.which("mount") is None:
        yield None
        return
    opts = f"size={size}" + (",ro" if readonly else "")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True)
    if r.returncode != 0:
        yield None
        return
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def remount(path: Path, opts: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{opts}", str(path)], check=True, capture_output=True)
