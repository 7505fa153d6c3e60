"""Build-on-first-use loader for the compiled CPU compositor (`cpu_kernel.cpp`).

The kernel is compiled with torch's cpp_extension (system g++ and the `ninja` wheel)
into ~/.cache/dshgs/torch_extensions/<name>, where <name> carries a hash of the source,
the compiler flags, the CPU model and flags, and the torch and Python versions, so an
edit, another CPU or a torch upgrade rebuilds instead of loading a stale module. Set
DSHGS_CACHE to move the cache. `load()` returns None (and logs why, once) when compiling
is impossible; callers then use the pure-PyTorch compositor.
"""
from __future__ import annotations

import hashlib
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


def load():
    """The compiled module (with `forward`/`backward`), or None if it cannot be built."""
    global _module, _failed
    if _module is not None or _failed is not None:
        return _module
    with _lock:
        if _module is not None or _failed is not None:
            return _module
        try:
            from torch.utils import cpp_extension

            _ensure_ninja_on_path()
            name = _module_name()
            build_dir = cache_dir() / name
            build_dir.mkdir(parents=True, exist_ok=True)
            if not (build_dir / f"{name}.so").exists():
                log.warning("compiling CPU rasterizer (once, ~1 min) into %s", build_dir)
            _module = cpp_extension.load(
                name=name,
                sources=[str(_SOURCE)],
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
