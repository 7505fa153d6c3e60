"""dshgs/runtime.py: the process settings the training loops rely on take effect."""
import ctypes
import ctypes.util
import os
import subprocess
import sys

import numpy as np
import pytest

from dshgs import runtime


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]


def _mallinfo2():
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    if not hasattr(libc, "mallinfo2"):
        pytest.skip("this libc has no mallinfo2 (glibc >= 2.33)")
    libc.mallinfo2.restype = _Mallinfo2
    return libc.mallinfo2


def test_a_freed_step_sized_block_stays_in_the_heap():
    # glibc's default serves a fresh 8 MB block by mmap (counted in hblkhd) and unmaps it
    # when freed; with the thresholds raised it comes from the heap and is reused.
    info = _mallinfo2()
    assert runtime.keep_freed_memory()
    before = info().hblkhd
    a = np.ones(2 * 1024 * 1024, np.float32)        # 8 MB
    during = info().hblkhd
    del a
    assert during - before < 1024 * 1024, "the 8 MB block was mmapped: the threshold did not take"
    b = np.ones(2 * 1024 * 1024, np.float32)
    assert info().hblkhd - before < 1024 * 1024
    assert float(b.sum()) == 2 * 1024 * 1024


def test_thread_env_is_set_before_torch_and_a_users_setting_wins():
    code = ("import os; import dshgs.cli; "
            "print(os.environ['OMP_WAIT_POLICY'], os.environ['GOMP_SPINCOUNT'])")
    env = {k: v for k, v in os.environ.items() if k not in runtime.THREAD_ENV}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["PASSIVE", "10000"]
    env["GOMP_SPINCOUNT"] = "0"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["PASSIVE", "0"]
