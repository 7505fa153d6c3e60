"""Process settings for the CPU training loops: OpenMP's waiting and glibc's freeing.

OpenMP threads wait for work between two parallel regions (torch's ops, the rasterizer's
loops). Spinning for libgomp's default 3 ms burns a core the other processes of a shared
machine need (2 spinning threads cost 5x the CPU of one in bench_raster), and not spinning
at all (`OMP_WAIT_POLICY=PASSIVE`) pays a futex wake-up at every one of a step's ~100
small ops. A short spin (GOMP_SPINCOUNT 10000, ~0.1 ms) bridges op to op and then sleeps:
measured on 05's step at 480x270 with 100k Gaussians, 2 threads: 99.5 ms wall and 156 ms
CPU passive, 81.8 ms wall and 148 ms CPU with the short spin. `THREAD_ENV` must be in the
environment before torch loads libgomp (`set_thread_env()` at the top of the CLI); a
user's own setting wins.

glibc returns freed memory to the kernel eagerly: a block over the mmap threshold is
unmapped when freed, and the top of the heap is trimmed once more than the trim threshold
is free. A training step allocates and frees tens of [H,W,C] temporaries of 1-20 MB each,
so every step paid for fresh pages (a page fault and zeroing per 4 KB): measured at
480x270, the loss's forward and backward took 37 ms with glibc's defaults and 24 ms with
the memory kept (`bench/bench_static_step.py`). `keep_freed_memory()` raises both
thresholds, so freed blocks stay in the process and are reused by the next step; the peak
resident size stays what the step's largest live set needs.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_TRIM_THRESHOLD = -1   # mallopt parameters, <malloc.h>
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024   # glibc's largest (HEAP_MAX_SIZE / 2 on 64-bit)
TRIM_THRESHOLD_BYTES = 1024 * 1024 * 1024

THREAD_ENV = {"OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "10000"}

_done = False


def set_thread_env() -> None:
    """THREAD_ENV into os.environ where the user has not set them (before torch loads)."""
    import os

    for k, v in THREAD_ENV.items():
        os.environ.setdefault(k, v)


def keep_freed_memory() -> bool:
    """Set glibc's mmap and trim thresholds for this process (once; a no-op off glibc).
    Returns whether they were set."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and other libcs have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _done = bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and \
        bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    return _done
