"""Stage 05's budget that follows the clip (steps_per_frame within [min_iterations,
iterations]), the early stop on held-out PSNR, and the per-part step timer."""
import math

import numpy as np

import pytest
import torch

from dshgs.static.config import StaticConfig
from dshgs.static.train import distinct_views, early_stop_due, growth_end
from dshgs.train.schedule import planned_iterations
from test_static_resume import small  # noqa: F401  (the 12-frame 64x36 courtyard fixture)


def test_planned_iterations_follow_the_clip_within_bounds():
    assert planned_iterations(StaticConfig(iterations=1500, steps_per_frame=0), 1000) == 1500  # off: fixed
    cfg = StaticConfig(iterations=4000, steps_per_frame=20, min_iterations=500)
    assert planned_iterations(cfg, 10) == 500                                   # floor
    assert planned_iterations(cfg, 99) == 1980                                  # 20 x 99
    assert planned_iterations(cfg, 1800) == 4000                                # ceiling
    # a floor above the ceiling: the ceiling wins (iterations is the most)
    assert planned_iterations(StaticConfig(iterations=300, steps_per_frame=1, min_iterations=500), 3) == 300


def _pose(angle_deg: float, centre_x: float) -> torch.Tensor:
    a = math.radians(angle_deg)
    m = torch.eye(4)
    m[:3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    m[0, 3] = -centre_x
    return m


def test_a_fixed_camera_is_one_training_view_however_many_frames():
    """04's fixed mode writes one pose for every frame: 05 plans its steps for one view
    (min_iterations), not 100 per frame; a moving camera's frames are each a view."""
    fixed = torch.stack([torch.eye(4)] * 74)
    moving = torch.stack([_pose(0.5 * i, 0.01 * i) for i in range(74)])
    turning = torch.stack([_pose(0.2 * i, 0.0) for i in range(74)])   # a pan: new views without translation
    everything = list(range(74))
    assert distinct_views(fixed, everything) == 1
    assert distinct_views(moving, everything) == 74
    assert distinct_views(turning, everything) == 74
    assert distinct_views(moving, [3, 5, 9]) == 3 and distinct_views(fixed, []) == 0
    # two tripod positions, each pose written with float32 noise far below a real move
    two = torch.stack([_pose(0.0, 0.0)] * 10 + [_pose(3.0, 0.2)] * 10)
    two += 1e-7 * torch.randn(two.shape, generator=torch.Generator().manual_seed(0))
    assert distinct_views(two, list(range(20))) == 2
    cfg = StaticConfig()   # 100 steps per view within [1500, 4000]
    assert planned_iterations(cfg, distinct_views(fixed, everything)) == 1500
    assert planned_iterations(cfg, distinct_views(moving, everything)) == 4000
    assert planned_iterations(cfg, distinct_views(moving, list(range(20)))) == 2000


def test_early_stop_rule():
    cfg = StaticConfig(early_stop_patience=2, early_stop_delta=0.1, min_iterations=200)
    steps = [100, 200, 300, 400]
    assert not early_stop_due(StaticConfig(), steps, [20, 21, 21, 21])          # off by default
    assert early_stop_due(cfg, steps, [20.0, 25.0, 25.05, 24.9])               # +0.05 < 0.1 twice
    assert not early_stop_due(cfg, steps, [20.0, 25.0, 25.05, 25.2])           # +0.2 counts
    assert not early_stop_due(cfg, steps[:2], [20.0, 19.0])                    # too few evaluations
    assert not early_stop_due(cfg, [50, 100, 150], [20.0, 19.0, 19.0])         # before min_iterations
    assert not early_stop_due(cfg, steps, [20.0, 25.0, math.nan, 24.0])        # NaN: keep going


def test_curve_evaluation_renders_a_fixed_spread_of_held_out_frames():
    """At most eval_frames of the held-out frames, evenly spread, first and last kept: the
    curves' cost per evaluation does not grow with the clip (400 frames hold out 50)."""
    from dshgs.static.train import eval_subset

    hold = list(range(0, 400, 8))
    sub = eval_subset(hold, 8)
    assert len(sub) == 8 and sub[0] == 0 and sub[-1] == 392 and sub == sorted(sub)
    gaps = np.diff(sub)
    assert gaps.max() - gaps.min() <= 8  # one held-out frame of slack from the rounding
    assert eval_subset(hold, 0) == hold and eval_subset(hold[:5], 8) == hold[:5]
    assert eval_subset([3, 11], 1) == [3]


def test_static_weights_are_bool(tmp_path):
    import numpy as np

    from dshgs import io
    from dshgs.train.inputs import static_weights

    m = np.zeros((8, 8), bool)
    m[0, 0] = True
    io.write_mask(tmp_path / "00000.png", m)
    w, _ = static_weights(tmp_path, [0, 1], (8, 8), 8, 8)
    assert w.dtype == torch.bool and w.shape == (2, 8, 8)
    assert int((~w[0]).sum()) == 1 and bool(w[1].all())


class Log:
    def __init__(self):
        self.lines = []

    def info(self, msg):
        self.lines.append(msg)


def test_growth_rule_ends_densification_when_held_out_psnr_stops_rising():
    """growth_end: the first evaluation after the first densification whose best held-out
    PSNR is less than growth_gain_db above the best `growth_window` evaluations before."""
    cfg = StaticConfig(growth_gain_db=0.1, growth_window=2)
    steps = [100, 200, 300, 400, 500, 600]
    assert growth_end(StaticConfig(), steps, [20, 20, 20, 20, 20, 20], 100) is None   # off by default
    # still rising by >= 0.1 dB every two evaluations: growth goes on
    assert growth_end(cfg, steps, [20.0, 21.0, 22.0, 22.2, 22.3, 22.45], 100) is None
    # 22.25 at 500 against 22.2 at 300 (two back): +0.05 < 0.1 -> ends at step 500
    assert growth_end(cfg, steps, [20.0, 21.0, 22.2, 22.22, 22.25, 23.0], 100) == 500
    # a dip does not end growth early: the best so far is compared, not the last value
    assert growth_end(cfg, steps, [20.0, 21.0, 22.0, 21.0, 22.3, 22.5], 100) is None
    # only evaluations after the first densification (start) decide, both ends of the window
    assert growth_end(cfg, steps, [20.0, 20.0, 20.0, 21.0, 22.0, 23.0], 250) is None
    assert growth_end(cfg, steps, [20.0, 20.0, 20.0, 20.0, 20.0, 20.0], 250) == 500
    # NaN (no held-out static pixel): no measure, no decision
    assert growth_end(cfg, steps, [20.0, math.nan, 20.0, 20.0, 20.0, 20.0], 100) is None


def test_steps_per_frame_and_early_stop_in_a_run(small):
    from dshgs.static.train import StepTimer, train_static

    torch.set_num_threads(1)
    data, xyz, rgb = small
    assert len(data.train) == 11  # 12 frames, frame 4 held out
    log = Log()
    res = train_static(data, xyz, rgb, StaticConfig(iterations=60, steps_per_frame=2, min_iterations=10,
                                                   eval_every=0, densify_start=10, densify_every=10), log=log)
    assert res.planned_steps == res.steps == 22 and len(res.curves["step"]) == 22
    assert res.stopped_early is None
    assert any("22 steps (2 per training frame x 11 frames" in s for s in log.lines) and res.views == 11
    ms = res.ms_per_step
    assert ms["steps"] == 22 and set(StepTimer.PARTS) <= set(ms)
    assert ms["total"] == pytest.approx(sum(ms[k] for k in StepTimer.PARTS), abs=0.05)
    assert 0 < ms["non_raster_share"] < 1 and ms["cpu_ms"]["total"] > 0

    # an unreachable gain (100 dB): the run ends at the first evaluation where the rule may
    # act (step 15: three evaluations, two after the best, past min_iterations 10)
    log = Log()
    res = train_static(data, xyz, rgb, StaticConfig(iterations=60, eval_every=5, min_iterations=10,
                                                   early_stop_patience=2, early_stop_delta=100.0), log=log)
    assert res.stopped_early == res.steps == 15 and res.planned_steps == 60
    assert len(res.curves["step"]) == 15 and res.curves["eval_step"] == [5, 10, 15]
    assert any(s.startswith("05_static: early stop at step 15 of 60") for s in log.lines)


def test_a_fixed_camera_run_plans_for_one_view(small):
    """The same 12 frames seen from one shared pose (04's fixed mode): 2 steps per view x 1
    view is under the floor, so the run trains min_iterations, and says why."""
    import dataclasses

    from dshgs.static.train import train_static

    torch.set_num_threads(1)
    data, xyz, rgb = small
    one = data.cams.viewmats[:1].expand_as(data.cams.viewmats).clone()
    fixed = dataclasses.replace(data, cams=dataclasses.replace(data.cams, viewmats=one))
    log = Log()
    res = train_static(fixed, xyz, rgb, StaticConfig(iterations=60, steps_per_frame=2, min_iterations=10,
                                                    eval_every=0, densify_start=10, densify_every=10), log=log)
    assert res.views == 1 and res.planned_steps == res.steps == 10
    assert any("10 steps (2 per training view x 1 distinct camera(s) of 11 frames" in s for s in log.lines)


def test_coarse_targets_average_the_frame_and_keep_only_fully_static_pixels():
    from dshgs.static.train import downsample_target, scale_intrinsics

    gt = torch.arange(4 * 6 * 3, dtype=torch.float32).reshape(4, 6, 3) / 72
    w = torch.ones(4, 6)
    w[0, 0] = 0  # one dynamic fine pixel: its whole 2x2 coarse pixel is unsupervised
    g, wc = downsample_target(gt, w, 3, 2)
    assert g.shape == (2, 3, 3) and wc.shape == (2, 3)
    np.testing.assert_allclose(g[1, 2].numpy(), gt[2:4, 4:6].reshape(-1, 3).mean(0).numpy(), rtol=1e-6)
    assert wc.tolist() == [[0, 1, 1], [1, 1, 1]]
    K = torch.tensor([[[100.0, 0, 3], [0, 110, 2], [0, 0, 1]]])
    # COLMAP convention: a point at pixel (u, v) lands at (u sx, v sy), the principal point too
    np.testing.assert_allclose(scale_intrinsics(K, 0.5, 0.5)[0].numpy(),
                               [[50, 0, 1.5], [0, 55, 1], [0, 0, 1]])


def test_coarse_to_fine_trains_the_first_steps_at_half_size(small):
    from dshgs.static.train import train_static

    torch.set_num_threads(1)
    data, xyz, rgb = small
    log = Log()
    base = dict(iterations=40, eval_every=0, densify_start=10, densify_every=10, densify_until=1.0, densify_stop=30)
    fine = train_static(data, xyz, rgb, StaticConfig(**base), log=log)
    res = train_static(data, xyz, rgb, StaticConfig(**base, coarse_fraction=0.5), log=log)
    W, H = data.cams.width, data.cams.height
    assert any(f"steps 0..20 at {W // 2}x{H // 2} (coarse), then {W}x{H}" in s for s in log.lines)
    assert res.steps == 40
    # it still learns the scene: the last steps' full-size PSNR within 1.5 dB of all-fine training
    assert np.mean(res.curves["psnr"][-10:]) > np.mean(fine.curves["psnr"][-10:]) - 1.5
    assert np.mean(res.curves["psnr"][-10:]) > np.mean(res.curves["psnr"][:5]) + 1.0


def test_densification_ends_at_a_fraction_of_the_planned_steps():
    from dshgs.static.train import densify_stop_step

    cfg = StaticConfig()                                   # cpu defaults: 100 per frame, [1500, 4000]
    assert planned_iterations(cfg, 35) == 3500 and densify_stop_step(cfg, 3500) == 2345
    assert planned_iterations(cfg, 5) == 1500 and densify_stop_step(cfg, 1500) == 1005
    assert planned_iterations(cfg, 200) == 4000 and densify_stop_step(cfg, 4000) == 2680
    assert densify_stop_step(StaticConfig(densify_stop=2000), 4000) == 2000            # densify_stop first
    paper = StaticConfig(iterations=10000, steps_per_frame=0, densify_stop=5000)
    assert densify_stop_step(paper, planned_iterations(paper, 35)) == 5000               # as before


def _densify_rounds(cfg: StaticConfig, n_train: int) -> int:
    """How many steps of the run its strategy clones/splits/prunes at (its own schedule)."""
    from dshgs.static.train import make_strategy

    total = planned_iterations(cfg, n_train)
    st = make_strategy(cfg, total, n_train)
    return sum(map(st.refines_at, range(total)))


def test_densification_rounds_follow_the_steps_per_frame_not_the_frame_rate():
    from dshgs.static.train import densify_interval

    # the DAVIS-sized clips (<= 100 training frames) keep 3DGS's 100 steps
    assert densify_interval(StaticConfig(), 79) == 100
    assert densify_interval(StaticConfig(), 350) == 350                          # one epoch
    assert densify_interval(StaticConfig(densify_epochs=0.5), 350) == 175
    assert densify_interval(StaticConfig(densify_epochs=0), 350) == 100          # steps alone
    # bench_scale's fixed budget (5 steps per training frame, no step limits): the same path
    # sampled at 2x and 4x the frame rate gets the same rounds; in steps alone, 2x and 4x
    per_frame = dict(steps_per_frame=5, min_iterations=1, iterations=10 ** 6)
    rounds = [_densify_rounds(StaticConfig(**per_frame), n) for n in (175, 350, 700)]
    assert rounds == [3, 3, 3]
    steps_only = [_densify_rounds(StaticConfig(**per_frame, densify_epochs=0), n) for n in (175, 350, 700)]
    assert steps_only == [4, 10, 22]
    # a 600-frame clip at the cpu defaults (4000 steps, 525 training frames): 5 rounds, not 25
    assert _densify_rounds(StaticConfig(), 525) == 5
    assert _densify_rounds(StaticConfig(densify_epochs=0), 525) == 25


def test_preview_hook_runs_once_early_and_renders_the_model_of_that_step(small, tmp_path):
    """preview_after_s: the hook is called once, at the first step past it, with the model as it
    is then; 05's previewer writes what render_frames gives at the training size."""
    from dshgs import io
    from dshgs.static.run import _previewer
    from dshgs.static.train import eval_background, render_frames, train_static
    from dshgs.train.preview import Preview

    torch.set_num_threads(1)
    data, xyz, rgb = small
    calls = []

    def hook(model, poses, info):
        calls.append(dict(info, means=model.means.detach().clone()))

    cfg = StaticConfig(iterations=12, steps_per_frame=0, eval_every=0, densify_start=100, pose_opt=False,
                       preview_after_s=1e-9)
    res = train_static(data, xyz, rgb, cfg, preview=hook)
    assert len(calls) == 1 and calls[0]["step"] == 1 and calls[0]["planned_steps"] == 12
    assert not torch.equal(calls[0]["means"], res.model.means)   # the model of step 1, not the final one
    shown = Preview(tmp_path, "05_static", 1e-9)
    _previewer(shown, data, replace_cfg(cfg, preview_frames=2))(res.model, None, {"step": 12})
    want, _ = render_frames(res.model, data.cams, [0, len(data.cams.frame_ids) - 1], cfg.sh_degree,
                            eval_background(cfg.background))
    last = data.cams.frame_ids[-1]
    got = io.read_image(tmp_path / "preview" / "render" / f"{last:05d}.png").astype(np.float64) / 255
    assert np.abs(got - want[1].numpy()).max() <= 0.5 / 255 + 1e-6


def replace_cfg(cfg, **kw):
    from dataclasses import replace
    return replace(cfg, **kw)


def test_significance_pruning_when_densification_ends(small):
    """prune_blend_share: once, at the step densification ends, the least significant
    Gaussians go (their count in the result and metrics), and the run goes on training the
    smaller model; off, nothing is pruned that way."""
    from dshgs.static.train import train_static

    torch.set_num_threads(1)
    data, xyz, rgb = small
    base = dict(iterations=40, steps_per_frame=0, eval_every=0, densify_start=5, densify_every=10,
                densify_until=0.5, pose_opt=False)
    off = train_static(data, xyz, rgb, StaticConfig(**base))
    on = train_static(data, xyz, rgb, StaticConfig(**base, prune_blend_share=0.05))
    assert off.significance_pruned == 0
    assert on.significance_pruned > 0
    assert len(on.model) == len(off.model) - on.significance_pruned   # same run up to step 21, then pruned
    assert on.steps == off.steps == 40


def test_held_out_cameras_take_their_trained_neighbours_pose_deltas():
    """neighbour_deltas: the mean delta of the nearest trained camera on each side (one side at
    a clip's end); the held-out evaluation renders at those poses (a gauge drift the loss
    cannot see moves neighbouring cameras alike)."""
    from dshgs.static.train import neighbour_deltas

    xi = torch.zeros(8, 6)
    for k in range(8):
        xi[k] = torch.tensor([k, 2.0 * k, 0, 0, 0, -k])
    train = [0, 1, 2, 4, 5, 7]
    got = neighbour_deltas(xi, train, [3, 6])
    torch.testing.assert_close(got, torch.stack([(xi[2] + xi[4]) / 2, (xi[5] + xi[7]) / 2]))
    # before the first / after the last trained camera: the one neighbour there is
    got = neighbour_deltas(xi, [2, 3, 4], [0, 7])
    torch.testing.assert_close(got, torch.stack([xi[2], xi[4]]))
