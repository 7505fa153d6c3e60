"""Build-on-first-use loader for the compiled CPU compositor (`cpu_kernel.cpp`).

The kernel is compiled with torch's cpp_extension (system g++ and the `ninja` wheel)
into ~/.cache/dshgs/torch_extensions/<name>, where <name> carries a hash of the source,
the compiler flags, the CPU model and flags, and the torch and Python versions, so an
edit, another CPU or a torch upgrade rebuilds instead of loading a stale module. Set
DSHGS_CACHE to move the cache. `load()` returns None (and logs why, once) when compiling
is impossible; callers then use the pure-PyTorch compositor.

The build compiles a copy of the sources staged inside its own folder, and a finished
build is imported without running ninja: cpp_extension's build file names the source
paths, so two checkouts of the same code (a CI clone, a worktree) sharing the cache
rewrote it in turn and each recompiled the same module (~40 s, in every stage process
that rendered after the other checkout had).
"""
from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import logging
import os
import sys
import threading
from pathlib import Path

log = logging.getLogger("dshgs.raster")

_SOURCE = Path(__file__).with_name("cpu_kernel.cpp")
# the parts it includes (one translation unit): a change to any of them is a new build
_PARTS = sorted(Path(__file__).with_name("kernel").glob("*.h"))
_lock = threading.Lock()
_module = None
_failed: str | None = None


def cache_dir() -> Path:
    root = Path(os.environ.get("DSHGS_CACHE", Path.home() / ".cache" / "dshgs"))
    return root / "torch_extensions"


# -march=native: the float32 compositor is written for vector units (AVX2 here), and the
# build is per machine anyway. -ffp-contract=fast lets the compiler use FMA.
CFLAGS = ["-O3", "-march=native", "-ffp-contract=fast", "-fopenmp", "-fno-math-errno"]


def _cpu_id() -> bytes:
    """The CPU model and feature flags: a -march=native build must not be loaded from a
    cache shared with a different CPU (e.g. a home directory on a cluster)."""
    try:
        lines = Path("/proc/cpuinfo").read_text(errors="replace").splitlines()
    except OSError:
        import platform

        return platform.processor().encode() + platform.machine().encode()
    keep = [ln for ln in lines if ln.split(":")[0].strip() in ("model name", "flags", "Features")]
    return "\n".join(sorted(set(keep))).encode()


def _module_name() -> str:
    import torch

    h = hashlib.sha1(_SOURCE.read_bytes())
    for part in _PARTS:
        h.update(part.name.encode() + b"\0" + part.read_bytes())
    h.update(torch.__version__.encode())
    h.update(sys.version.encode())
    h.update(" ".join(CFLAGS).encode())
    h.update(_cpu_id())
    return f"dshgs_raster_cpu_{h.hexdigest()[:12]}"


def _ensure_ninja_on_path() -> None:
    """cpp_extension runs `ninja` as a program; the wheel installs it beside python."""
    try:
        import ninja  # the PyPI wheel

        bin_dir = getattr(ninja, "BIN_DIR", None)
    except ImportError:
        bin_dir = None
    extra = [d for d in (bin_dir, os.path.dirname(sys.executable)) if d]
    path = os.environ.get("PATH", "")
    for d in extra:
        if d not in path.split(os.pathsep):
            path = d + os.pathsep + path
    os.environ["PATH"] = path


def _stage_sources(build_dir: Path) -> Path:
    """Copy the kernel's sources into build_dir/src (same relative layout: the .cpp
    includes "kernel/*.h") and return the .cpp there. The folder's name is the sources'
    hash, so what is there is either absent or already these bytes; each file is written
    to a temporary name and renamed, so a concurrent build never reads half a file."""
    src = build_dir / "src"
    for path, rel in [(_SOURCE, _SOURCE.name)] + [(p, f"kernel/{p.name}") for p in _PARTS]:
        dest = src / rel
        data = path.read_bytes()
        if dest.is_file() and dest.read_bytes() == data:
            continue
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(f".{dest.name}.{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, dest)
    return src / _SOURCE.name


def _import_built(name: str, build_dir: Path):
    """The finished module of an earlier build, or None (absent, or not importable: a
    build killed while linking; the caller rebuilds it)."""
    so = build_dir / f"{name}.so"
    if not so.is_file():
        return None
    with _build_lock(build_dir):  # a build in progress elsewhere finishes first
        try:
            spec = importlib.util.spec_from_file_location(name, so)
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            return module
        except (ImportError, OSError) as exc:
            log.warning("CPU rasterizer build in %s does not load (%s); rebuilding it", build_dir, exc)
            so.unlink(missing_ok=True)
            return None


@contextlib.contextmanager
def _build_lock(build_dir: Path):
    """The advisory lock cpp_extension holds on build_dir/lock while it builds (flock; the
    file itself stays). Without fcntl (not POSIX) no lock is taken."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    fd = os.open(build_dir / "lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def load():
    """The compiled module (with `forward`/`backward`), or None if it cannot be built."""
    global _module, _failed
    if _module is not None or _failed is not None:
        return _module
    with _lock:
        if _module is not None or _failed is not None:
            return _module
        try:
            name = _module_name()
            build_dir = cache_dir() / name
            _module = _import_built(name, build_dir)
            if _module is not None:
                return _module
            from torch.utils import cpp_extension

            _ensure_ninja_on_path()
            build_dir.mkdir(parents=True, exist_ok=True)
            log.warning("compiling CPU rasterizer (once, ~1 min) into %s", build_dir)
            _module = cpp_extension.load(
                name=name,
                sources=[str(_stage_sources(build_dir))],
                extra_cflags=CFLAGS,
                extra_ldflags=["-fopenmp"],
                build_directory=str(build_dir),
                verbose=False,
            )
        except Exception as exc:  # any build problem: fall back, say why once
            _failed = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc).strip() else ''}"
            log.warning("CPU rasterizer kernel unavailable (%s); using the PyTorch fallback",
                        _failed)
            _module = None
    return _module


def failure_reason() -> str | None:
    """Why the last `load()` failed, or None."""
    return _failed
