"""Stage 06's budget: how many steps, and how many 4D Gaussians, the movers get.

Steps follow the clip by stage 05's rule (train/schedule.py: `steps_per_frame` x training
frames within [`min_iterations`, `iterations`]); densification ends at `refine_until` of them (or at
`refine_stop`, whichever is first).

The Gaussian cap follows the movers' error instead of a fixed number. It starts at
`budget_start` (at least the initial count) and is raised by `budget_growth` after a
refinement that the cap cut short (more Gaussians wanted to grow than there was room for)
once the dynamic pixels' PSNR has stopped rising: its trend over the last `TREND_READINGS`
refinement intervals (the least-squares slope, dB per interval) is under `budget_gain_db`.
The model at its present size no longer improves while its gradients still ask for more
Gaussians, so capacity, not optimisation, is what is missing. While the error still falls
the cap stays. Measured on DAVIS horsejump-high (bench notes in the stage README): growing
whenever the PSNR still rose took the layer from 20k to 59k Gaussians and its dynamic PSNR
from 19.2 to 18.5 dB (new Gaussians split the few visits each one gets); judging each
interval against the one before grew it to 138k on the dip that every growth itself causes,
for no gain (19.67 against 19.63 dB at 2000 steps) in twice the time. A trend over several
intervals sees through that dip, but even it cost 0.8 dB there (18.80 against 19.63, cap
20k -> 28k), so the default `budget_growth` is 1: a fixed cap, the rule opt-in. A larger cap
from the start is another matter: with the rest of the run fixed, a cap of 60k instead of 20k
gave every DAVIS mover tried 0.2-0.9 dB inside its masks (horsejump-high 20.84 -> 21.44,
car-roundabout 21.49 -> 22.06, car-shadow 22.69 -> 23.56, bmx-trees 17.21 -> 17.44) for
35-95 s more, so `budget_start` is 60k: the Gaussians are there while densification still
places them, instead of arriving late and splitting the visits. The cap
never passes the ceiling: `gaussians_per_dynamic_pixel` x the dynamic pixels of the
training frames (a small mover gets a small layer), and `max_gaussians` (memory and time).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from .config import DynamicConfig

TREND_READINGS = 4   # intervals the PSNR trend is fitted over (at least 3 before any growth)


def refine_stop_step(cfg: DynamicConfig, planned: int) -> int:
    """The end of densification: `refine_until` of the planned steps, at most refine_stop."""
    return min(int(cfg.refine_stop), int(round(cfg.refine_until * planned)))


def gaussian_ceiling(area: int, cfg: DynamicConfig, n_init: int) -> int:
    """The most 4D Gaussians the scene may get: gaussians_per_dynamic_pixel x `area` (the
    dynamic pixels of the training frames; every pixel in all4d), at least the initial
    count, at most max_gaussians."""
    want = int(math.ceil(cfg.gaussians_per_dynamic_pixel * area))
    return int(min(cfg.max_gaussians, max(want, n_init)))


@dataclass
class ErrorDrivenBudget:
    """The cap of the 4D layer, raised when the error stalls at the cap (module docstring).
    `observe` each step's squared error inside the dynamic masks; `after_refine` at each
    refinement returns the cap for the next one. `trace` says what was decided, and why."""
    cap: int
    ceiling: int
    growth: float = 1.5
    gain_db: float = 0.1
    sse: float = 0.0
    count: float = 0.0
    readings: list = field(default_factory=list)   # interval PSNRs, oldest first
    trace: list = field(default_factory=list)

    @classmethod
    def from_config(cls, cfg: DynamicConfig, area: int, n_init: int) -> "ErrorDrivenBudget":
        ceiling = gaussian_ceiling(area, cfg, n_init)
        return cls(cap=min(ceiling, max(int(cfg.budget_start), n_init)), ceiling=ceiling,
                   growth=float(cfg.budget_growth), gain_db=float(cfg.budget_gain_db))

    def observe(self, sse: float, count: float) -> None:
        """One step: the sum of squared errors over `count` dynamic pixel values."""
        if count > 0:
            self.sse += float(sse)
            self.count += float(count)

    def after_refine(self, step: int, capped: bool, n: int) -> int:
        """One refinement at `step` (`capped`: the cap cut its growth; n: Gaussians after it)."""
        psnr = None
        if self.count > 0:
            psnr = 10.0 * math.log10(1.0 / max(self.sse / self.count, 1e-12))
        if psnr is not None:
            self.readings = (self.readings + [psnr])[-TREND_READINGS:]
        gain = trend(self.readings) if (psnr is not None and len(self.readings) >= 3) else None
        stalled = gain is not None and gain < self.gain_db
        grew = bool(capped and stalled and self.cap < self.ceiling and self.growth > 1)
        if grew:
            self.cap = min(self.ceiling, int(math.ceil(self.cap * self.growth)))
            self.readings = []  # the next trend is of the model at its new size
        self.trace.append({"step": int(step), "psnr_dynamic": None if psnr is None else round(psnr, 3),
                           "gain_db": None if gain is None else round(gain, 3), "capped": bool(capped),
                           "gaussians": int(n), "cap": int(self.cap), "grew": grew})
        self.sse = self.count = 0.0
        return self.cap

    def state_dict(self) -> dict:
        return {"cap": self.cap, "ceiling": self.ceiling, "sse": self.sse, "count": self.count,
                "readings": list(self.readings), "trace": list(self.trace)}

    def load_state_dict(self, d: dict) -> None:
        self.cap, self.ceiling = int(d["cap"]), int(d["ceiling"])
        self.sse, self.count = float(d["sse"]), float(d["count"])
        self.readings, self.trace = list(d["readings"]), list(d["trace"])


def trend(values: list[float]) -> float:
    """Least-squares slope of `values` against their index (units per reading)."""
    n = len(values)
    xm, ym = (n - 1) / 2.0, sum(values) / n
    den = sum((i - xm) ** 2 for i in range(n))
    return sum((i - xm) * (v - ym) for i, v in enumerate(values)) / den if den else 0.0
