"""Signs of life for long loops: a tqdm bar on a terminal, log lines everywhere else.

    for step in progress_for(tty, log)(range(n), total=n, desc="05_static"):
        ...
        bar.set_postfix(loss=..., psnr=...)   # shown on the bar, and in the next log line

Off a terminal (SLURM, nohup, CI) a bar prints nothing useful, so `LogProgress` logs one
line at least every `every_s` seconds or every `every_frac` of the loop, whichever comes
first, and at its end:

    05_static: 150/1500 (10%) loss=0.0412 psnr=24.31 n=8123 | 3.2 it/s, 47 s elapsed, ETA 7m 02s
"""
from __future__ import annotations

import logging
import os
import time
from typing import Iterable

EVERY_S = 30.0
EVERY_FRAC = 0.10
# a loop that is over sooner says nothing (a log line per 10 % of a blink is noise);
# DSHGS_PROGRESS_MIN_S overrides it (0: every loop logs)
MIN_S = float(os.environ.get("DSHGS_PROGRESS_MIN_S", "2.0"))


def _duration(s: float) -> str:
    s = int(round(s))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60}m {s % 60:02d}s"
    return f"{s // 3600}h {s % 3600 // 60:02d}m"


class LogProgress:
    """Iterate `iterable`, logging a progress line at least every `every_s` seconds or every
    `every_frac` of `total` items (see the module docstring). tqdm's `set_postfix` works."""

    def __init__(self, iterable: Iterable | None, total: int | None = None, desc: str | None = None,
                 log: logging.Logger | None = None, every_s: float = EVERY_S,
                 every_frac: float = EVERY_FRAC, min_s: float | None = None, clock=time.monotonic):
        self.iterable = iterable
        if total is None and iterable is not None:
            try:
                total = len(iterable)  # type: ignore[arg-type]
            except TypeError:
                total = None
        self.total, self.desc = total, desc or "progress"
        self.log = log or logging.getLogger("dshgs.progress")
        self.every_s, self.every_frac, self.clock = every_s, every_frac, clock
        self.min_s = float(os.environ.get("DSHGS_PROGRESS_MIN_S", MIN_S)) if min_s is None else min_s
        self.postfix: dict[str, object] = {}
        self.n = 0
        self.lines = 0
        self._begin()

    def set_postfix(self, ordered_dict=None, refresh: bool = True, **kw) -> None:
        self.postfix = {**(ordered_dict or {}), **kw}

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        self.desc = desc or self.desc

    def close(self) -> None:
        pass

    def _begin(self) -> None:
        self._start = self._last = self.clock()
        self._last_n = 0
        self._step = max(1, int(round(self.total * self.every_frac))) if self.total else None
        self._next = self._step

    def __iter__(self):
        self._begin()  # the clock starts with the loop
        for item in self.iterable:
            yield item
            self.update()

    def update(self, k: int = 1) -> None:
        """k more items done (also for loops that report through a callback, e.g. COLMAP's
        mapper: the clock then starts when the LogProgress is made)."""
        now = self.clock()
        self.n += k
        done = self.total is not None and self.n >= self.total
        due = done or now - self._last >= self.every_s or (self._next is not None and self.n >= self._next)
        if due and now - self._start >= self.min_s:
            self._line(now - self._start, now - self._last, self.n - self._last_n)
            self._last, self._last_n = now, self.n
        while due and self._next is not None and self._next <= self.n:
            self._next += self._step

    def _line(self, elapsed: float, dt: float, dn: int) -> None:
        # the rate since the previous line: a slow start (a kernel build, a cache warming)
        # does not distort the ETA for the rest of the loop
        rate = dn / dt if dt > 0 else float("inf")
        parts = [f"{self.desc}: {self.n}"]
        if self.total:
            parts[0] += f"/{self.total} ({100.0 * self.n / self.total:.0f}%)"
        parts += [f"{k}={v}" for k, v in self.postfix.items()]
        tail = f"| {rate:.2f} it/s, {_duration(elapsed)} elapsed"
        if self.total and self.n < self.total and rate > 0:
            tail += f", ETA {_duration((self.total - self.n) / rate)}"
        self.log.info(" ".join(parts + [tail]))
        self.lines += 1


def progress_for(tty: bool, log: logging.Logger | None = None):
    """progress(iterable, total=None, desc=None): a tqdm bar when `tty`, else LogProgress."""
    def progress(iterable, total=None, desc=None):
        if tty:
            from tqdm.auto import tqdm

            return tqdm(iterable, total=total, desc=desc, dynamic_ncols=True, leave=False)
        return LogProgress(iterable, total=total, desc=desc, log=log)
    return progress
