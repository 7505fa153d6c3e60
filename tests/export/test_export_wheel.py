"""`pip install .` works outside the checkout: the wheel carries pipeline.yaml and stages/ as
package data (dshgs/pipeline_data/), and an installed `dshgs` in a fresh venv, run from a
folder that is not the checkout, synthesizes a scene and runs it up to 02_roma with them.
The fresh venv borrows the dependencies (torch, ...) from the test's own environment
through a .pth line instead of downloading them, and installs the wheel itself with
--no-deps; the checkout is not on its path."""
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _sh(*cmd, cwd, timeout=300):
    # no PYTHONPATH: the installed wheel, not a checkout on the path, must be what runs
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                       stdin=subprocess.DEVNULL, env=env)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    return r


def test_wheel_installs_and_runs_outside_the_checkout(tmp_path):
    pytest.importorskip("setuptools", reason="building the wheel needs setuptools")
    src = tmp_path / "src"  # build from a copy: the shared checkout gets no build/ or egg-info
    src.mkdir()
    for name in ("pyproject.toml", "setup.py", "README.md", "pipeline.yaml"):
        shutil.copy2(REPO / name, src / name)
    for name in ("lib", "stages"):
        shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    _sh(sys.executable, "-m", "pip", "wheel", ".", "--no-deps", "--no-build-isolation", "-q", "-w", tmp_path / "dist",
        cwd=src)
    wheel = next((tmp_path / "dist").glob("dshgs-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "dshgs/pipeline_data/pipeline.yaml" in names
    assert "dshgs/pipeline_data/stages/05_static/stage.py" in names and "dshgs/raster/cpu_kernel.cpp" in names
    assert "dshgs/raster/kernel/composite_simd.h" in names   # the kernel's parts ship with it
    assert {"dshgs/export/web/index.html", "dshgs/export/web/viewer.js"} <= set(names)  # the --web viewer

    venv = tmp_path / "venv"
    _sh(sys.executable, "-m", "venv", "--without-pip", venv, cwd=tmp_path)
    py = venv / "bin" / "python"
    site = Path(_sh(py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])", cwd=tmp_path).stdout.strip())
    (site / "borrowed-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _sh(sys.executable, "-m", "pip", "--python", py, "install", "-q", "--no-deps", wheel, cwd=tmp_path)
    work = tmp_path / "elsewhere"
    work.mkdir()
    where = _sh(py, "-c", "import dshgs, sys; print(dshgs.__file__)", cwd=work).stdout
    assert str(site) in where and str(REPO) not in where
    dshgs = venv / "bin" / "dshgs"
    assert "dshgs " in _sh(dshgs, "--version", cwd=work).stdout
    _sh(dshgs, "synth", "courtyard", "--out", "scene", "--frames", 4, "--size", "64x36", cwd=work)
    r = _sh(dshgs, "run", "scene", "--until", "02_roma", "--no-progress", cwd=work, timeout=600)
    assert (work / "artifacts" / "scene" / "02_roma").is_dir() and not (work / "artifacts" / "scene" / "03_classify").exists()
    assert "02_roma" in r.stdout
