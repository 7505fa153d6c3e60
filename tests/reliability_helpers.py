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


# --------------------------------------------------------------------------- finite values

def _ply_vertices(path: Path):
    """The vertex table of a binary little-endian PLY as a numpy structured array."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    types = {"float": "<f4", "float32": "<f4", "double": "<f8", "uchar": "u1", "uint8": "u1", "int": "<i4",
             "int32": "<i4", "uint": "<u4", "uint32": "<u4", "short": "<i2", "ushort": "<u2"}
    n, fields, in_vertex = 0, [], False
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n, in_vertex = int(parts[2]), True
        elif parts[:1] == ["element"]:
            in_vertex = False
        elif parts[:1] == ["property"] and in_vertex:
            fields.append((parts[-1], types[parts[1]]))
    return np.frombuffer(data, dtype=np.dtype(fields), count=n, offset=end)


def nonfinite(root: Path) -> list[str]:
    """Every NaN/Inf in the numeric files under `root` (NPZ, NPY, EXR, JSON, PLY, PT, COLMAP
    models), as "file: what"; [] when all is finite."""
    import json as _json

    bad: list[str] = []
    root = Path(root)

    def check(name, arr):
        arr = np.asarray(arr)
        if arr.dtype.names:
            for f in arr.dtype.names:
                check(f"{name}.{f}", arr[f])
        elif np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.complexfloating):
            n = int(arr.size - np.count_nonzero(np.isfinite(arr)))
            if n:
                bad.append(f"{name}: {n} non-finite")

    def reject(token):
        raise ValueError(token)

    for p in sorted(root.rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(root).as_posix()
        try:
            if p.suffix == ".npz":
                with np.load(p, allow_pickle=False) as z:
                    for k in z.files:
                        check(f"{rel}[{k}]", z[k])
            elif p.suffix == ".npy":
                check(rel, np.load(p, allow_pickle=False))
            elif p.suffix == ".exr":
                from dshgs import io

                for k, v in io.read_exr(p).items():
                    check(f"{rel}[{k}]", v)
            elif p.suffix == ".json":
                try:
                    _json.loads(p.read_text(), parse_constant=reject)
                except ValueError as e:
                    bad.append(f"{rel}: {e}")
            elif p.suffix == ".ply":
                check(rel, _ply_vertices(p))
            elif p.suffix == ".pt":
                import torch

                def walk(name, o):
                    if isinstance(o, torch.Tensor):
                        if o.is_floating_point() and not bool(torch.isfinite(o).all()):
                            bad.append(f"{name}: non-finite")
                    elif isinstance(o, dict):
                        for k, v in o.items():
                            walk(f"{name}.{k}", v)
                    elif isinstance(o, (list, tuple)):
                        for i, v in enumerate(o):
                            walk(f"{name}[{i}]", v)
                    elif isinstance(o, float) and not np.isfinite(o):
                        bad.append(f"{name}: non-finite")

                walk(rel, torch.load(p, map_location="cpu", weights_only=True))
            elif p.name == "points3D.bin":
                import pycolmap

                r = pycolmap.Reconstruction(str(p.parent))
                check(f"{rel}[xyz]", np.array([pt.xyz for pt in r.points3D.values()]).reshape(-1, 3))
                for im in r.images.values():
                    m = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
                    check(f"{rel}[pose {im.name}]", m.matrix())
        except Exception as e:  # unreadable is a finding too
            bad.append(f"{rel}: unreadable ({type(e).__name__}: {e})")
    return bad
