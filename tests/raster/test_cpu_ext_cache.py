"""The compiled kernel's cache: one build per source content, whichever checkout loads it."""
from __future__ import annotations

import os
import threading

import pytest

from dshgs.raster import cpu_ext


@pytest.fixture
def fresh_loader(monkeypatch):
    """cpu_ext with its module-level memo cleared (restored afterwards)."""
    monkeypatch.setattr(cpu_ext, "_module", None)
    monkeypatch.setattr(cpu_ext, "_failed", None)
    return cpu_ext


def test_a_finished_build_loads_without_running_the_build(fresh_loader, monkeypatch):
    if cpu_ext.load() is None:
        pytest.fail(f"compiled kernel did not build: {cpu_ext.failure_reason()}")
    fresh_loader._module = None

    def no_build(**kw):
        raise AssertionError("cpp_extension.load ran although the module was built")

    from torch.utils import cpp_extension

    monkeypatch.setattr(cpp_extension, "load", no_build)
    m = fresh_loader.load()
    assert m is not None and fresh_loader.failure_reason() is None
    assert hasattr(m, "forward") and hasattr(m, "backward")


def test_sources_are_staged_in_the_build_folder_with_their_layout(tmp_path):
    cpp = cpu_ext._stage_sources(tmp_path)
    assert cpp == tmp_path / "src" / "cpu_kernel.cpp"
    assert cpp.read_bytes() == cpu_ext._SOURCE.read_bytes()
    for part in cpu_ext._PARTS:   # cpu_kernel.cpp includes "kernel/<name>.h"
        assert (tmp_path / "src" / "kernel" / part.name).read_bytes() == part.read_bytes()
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "src").rglob("*") if p.is_file()}
    cpu_ext._stage_sources(tmp_path)   # unchanged bytes are not rewritten (ninja sees no edit)
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "src").rglob("*") if p.is_file()} == before
    assert not list(tmp_path.rglob("*.tmp"))


def test_a_broken_build_is_removed_and_rebuilt_not_loaded(tmp_path, caplog):
    name = "dshgs_raster_cpu_broken"
    (tmp_path / f"{name}.so").write_bytes(b"\x7fELF cut short by a killed linker")
    assert cpu_ext._import_built(name, tmp_path) is None
    assert not (tmp_path / f"{name}.so").exists()
    assert "rebuilding" in caplog.text


def test_a_build_in_progress_is_waited_for_not_imported_half_written(tmp_path):
    fcntl = pytest.importorskip("fcntl")
    name = "dshgs_raster_cpu_linking"
    (tmp_path / f"{name}.so").write_bytes(b"\x7fELF being written")
    fd = os.open(tmp_path / "lock", os.O_RDWR | os.O_CREAT)   # cpp_extension's lock: it is linking
    fcntl.flock(fd, fcntl.LOCK_EX)
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("m", cpu_ext._import_built(name, tmp_path)))
    t.start()
    t.join(0.5)
    assert t.is_alive() and (tmp_path / f"{name}.so").exists()   # waiting, nothing read or removed
    os.close(fd)   # the build ends (here: with a file that does not load)
    t.join(10)
    assert not t.is_alive() and result["m"] is None and not (tmp_path / f"{name}.so").exists()
