"""Stage 06's budget (dynamic/budget.py): steps per frame, and the error-driven Gaussian cap."""
from __future__ import annotations

import math

import pytest

from dshgs.dynamic.budget import ErrorDrivenBudget, gaussian_ceiling, refine_stop_step, trend
from dshgs.dynamic.config import DynamicConfig
from dshgs.train.schedule import planned_iterations


@pytest.mark.parametrize("frames, spf, expect", [
    (50, 40.0, 2000),    # 40 per frame
    (90, 40.0, 3000),    # at most `iterations`
    (10, 40.0, 1200),    # at least `min_iterations`
    (50, 0.0, 3000),     # steps_per_frame 0: exactly `iterations`
])
def test_planned_steps_follow_the_clip(frames, spf, expect):
    cfg = DynamicConfig(iterations=3000, min_iterations=1200, steps_per_frame=spf)
    assert planned_iterations(cfg, frames) == expect


def test_small_iterations_win_over_min_iterations():
    # tests and quick runs set a few steps: they get exactly those
    assert planned_iterations(DynamicConfig(iterations=30), 200) == 30


def test_densification_ends_at_a_fraction_of_the_plan_or_at_refine_stop():
    assert refine_stop_step(DynamicConfig(refine_until=0.75, refine_stop=15000), 2000) == 1500
    assert refine_stop_step(DynamicConfig(refine_until=0.75, refine_stop=900), 2000) == 900


def test_ceiling_is_per_dynamic_pixel_within_max_and_never_below_the_init():
    cfg = DynamicConfig(gaussians_per_dynamic_pixel=0.5, max_gaussians=150000)
    assert gaussian_ceiling(10001, cfg, 100) == 5001           # ceil(0.5 x 10001)
    assert gaussian_ceiling(10 ** 7, cfg, 100) == 150000
    assert gaussian_ceiling(10, cfg, 300) == 300


def _interval(b: ErrorDrivenBudget, psnr_db: float, pixels: int = 1000) -> None:
    """Feed one refinement interval whose error is exactly `psnr_db` (images in [0, 1])."""
    mse = 10 ** (-psnr_db / 10)
    for _ in range(4):
        b.observe(mse * pixels, pixels)


def test_budget_psnr_is_the_interval_psnr_of_the_dynamic_pixels():
    b = ErrorDrivenBudget(cap=100, ceiling=1000)
    _interval(b, 23.5)
    b.after_refine(100, capped=False, n=80)
    assert b.trace[-1]["psnr_dynamic"] == pytest.approx(23.5, abs=1e-3)
    assert b.trace[-1]["gain_db"] is None and not b.trace[-1]["grew"]


def test_trend_is_the_least_squares_slope():
    assert trend([1.0, 2.0, 3.0, 4.0]) == pytest.approx(1.0)
    assert trend([0.0, 1.0, 0.0, 1.0]) == pytest.approx(0.2)   # an alternating dip: a small trend
    assert trend([5.0]) == 0.0


def _feed(b: ErrorDrivenBudget, psnrs, capped=True) -> list[int]:
    caps = []
    for psnr in psnrs:
        _interval(b, psnr)
        caps.append(b.after_refine(100 * (len(b.trace) + 1), capped=capped, n=b.cap))
    return caps


def test_cap_grows_when_the_error_stalls_at_the_cap_and_not_while_it_still_falls():
    b = ErrorDrivenBudget(cap=1000, ceiling=10 ** 6, growth=1.5, gain_db=0.1)
    # rising 1 dB an interval: optimisation still pays, the cap stays
    assert _feed(b, [15.0, 16.0, 17.0, 18.0, 19.0]) == [1000] * 5
    # the error flattens: the trend of the last 4 readings drops under 0.1 dB an interval
    assert _feed(b, [19.05, 19.08, 19.1]) == [1000, 1000, 1500]   # trends 0.72, 0.33, 0.03
    assert [t["grew"] for t in b.trace].count(True) == 1
    # after growing, the trend starts afresh: 3 readings before the next verdict
    assert _feed(b, [19.12, 19.3]) == [1500, 1500]
    assert _feed(b, [19.1]) == [2250]                              # trend -0.01


def test_the_dip_after_a_growth_does_not_read_as_a_stall():
    # measured on horsejump-high: the interval after a refinement that fills new room dips;
    # judged against the interval before it, that dip read as a stall and grew the layer
    # to the ceiling. The trend of the readings since the growth sees the recovery.
    b = ErrorDrivenBudget(cap=1000, ceiling=10 ** 6, growth=1.5, gain_db=0.1)
    assert _feed(b, [19.0, 19.02, 19.03]) == [1000, 1000, 1500]
    assert _feed(b, [18.4, 19.0, 19.3, 19.6, 19.9]) == [1500] * 5   # a pairwise rule: 18.4 < 19.03, grow


def test_cap_does_not_grow_when_nothing_was_left_out_or_at_the_ceiling():
    b = ErrorDrivenBudget(cap=1000, ceiling=1200, growth=1.5, gain_db=0.1)
    assert _feed(b, [20.0, 20.0, 20.0], capped=False) == [1000] * 3   # stalled, but room was left
    assert _feed(b, [20.0]) == [1200]                                    # grows, clamped to the ceiling
    assert _feed(b, [20.0, 20.0, 20.0]) == [1200] * 3
    assert not any(t["grew"] for t in b.trace[-3:])


def test_cap_never_grows_without_an_error_reading():
    # an interval without any dynamic pixel (e.g. the frames' masks are empty) says nothing
    b = ErrorDrivenBudget(cap=1000, ceiling=10 ** 6)
    for step in (100, 200, 300, 400):
        assert b.after_refine(step, capped=True, n=1000) == 1000


def test_budget_state_round_trips_for_resume():
    b = ErrorDrivenBudget(cap=1000, ceiling=5000)
    _feed(b, [20.0, 20.01])
    _interval(b, 20.02)
    c = ErrorDrivenBudget(cap=1, ceiling=1)
    c.load_state_dict(b.state_dict())
    assert c.after_refine(300, capped=True, n=1000) == b.after_refine(300, capped=True, n=1000) == 1500
    assert c.trace == b.trace


def test_from_config_starts_at_budget_start_within_the_ceiling():
    cfg = DynamicConfig(budget_start=20000, gaussians_per_dynamic_pixel=0.5, max_gaussians=150000)
    assert ErrorDrivenBudget.from_config(cfg, area=10 ** 6, n_init=15000).cap == 20000
    assert ErrorDrivenBudget.from_config(cfg, area=10 ** 6, n_init=25000).cap == 25000
    small = ErrorDrivenBudget.from_config(cfg, area=8000, n_init=300)
    assert small.cap == small.ceiling == 4000
    assert math.isclose(ErrorDrivenBudget.from_config(DynamicConfig(budget_growth=1.5), 10 ** 6, 1).growth, 1.5)
