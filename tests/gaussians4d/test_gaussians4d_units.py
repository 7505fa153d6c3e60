"""4D Gaussian building blocks (gaussians4d/): init under masks, densify/prune, demotion,
the time marginal, the npz round trip, compositing."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dshgs.gaussians4d import slicing
from dshgs.gaussians4d.demote import DemoteConfig, time_invariant, to_static
from dshgs.gaussians.model import GaussianModel
from dshgs.gaussians.strategy import DefaultStrategy
from dshgs.gaussians4d.densify import Strategy4D, visible_somewhen
from dshgs.gaussians4d.init import MaskInitConfig, points_from_masks
from dshgs.gaussians4d.model import PARAM_NAMES, Gaussians4D
from dshgs.gaussians4d.render import composite, render_dynamic, render_joint, render_static
from dshgs.gaussians4d.static_layer import StaticLayer
from dshgs.dynamic.train import DynamicConfig, _optimizer, make_strategy

torch.set_num_threads(1)
K = torch.tensor([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
EYE = torch.eye(4)
W, H = 64, 48


def _model(xyz, t, time_std, rgb=(0.8, 0.2, 0.1), spatial=0.05, opacity=0.9, **kw):
    xyz = torch.as_tensor(xyz, dtype=torch.float32).reshape(-1, 3)
    n = xyz.shape[0]
    return Gaussians4D.from_points(xyz, torch.as_tensor(t, dtype=torch.float32).expand(n),
                                   torch.tensor(rgb).expand(n, 3), spatial, time_std,
                                   opacity=opacity, **kw)


def test_points_from_masks_sit_in_front_of_the_background_and_project_back():
    h, w = 40, 60
    Kn = np.array([[50.0, 0, 30], [0, 50.0, 20], [0, 0, 1]])
    viewmats = np.stack([np.eye(4), np.eye(4)])
    viewmats[1, 0, 3] = 0.3  # second camera moved
    depth = np.full((h, w), 5.0)
    mask0 = np.zeros((h, w), bool)
    mask0[10:20, 20:35] = True
    masks = [mask0, np.zeros((h, w), bool)]
    # the ground in front of the object's foot: nearer depth just below the mask
    depth[20:23, 20:35] = 4.0
    imgs = [np.full((h, w, 3), 0.25, np.float32), np.zeros((h, w, 3), np.float32)]
    cfg = MaskInitConfig(points_per_frame=100, pixels_per_point=1.0, ring_px=3, ring_percentile=20)
    pts = points_from_masks(masks, [depth, depth], imgs, viewmats, Kn, np.array([0.0, 1.0]), cfg)
    assert len(pts["xyz"]) == 100 and np.all(pts["t"] == 0.0) and np.all(pts["frame"] == 0)
    # ring = 3 px around the mask, partly on the 4.0 ground: the 20th percentile is 4.0
    np.testing.assert_allclose(pts["depth"], 4.0)
    np.testing.assert_allclose(pts["xyz"][:, 2], 4.0)
    u = Kn[0, 0] * pts["xyz"][:, 0] / pts["xyz"][:, 2] + Kn[0, 2]
    v = Kn[1, 1] * pts["xyz"][:, 1] / pts["xyz"][:, 2] + Kn[1, 2]
    assert np.all((u >= 20) & (u < 35) & (v >= 10) & (v < 20))  # inside the mask's pixels
    np.testing.assert_allclose(pts["rgb"], 0.25)
    # never behind the background: a deeper ring is clamped to 0.98 x the depth behind
    pts = points_from_masks(masks, [np.full((h, w), 5.0), None], imgs, viewmats, Kn,
                            np.array([0.0, 1.0]), cfg)
    np.testing.assert_allclose(pts["depth"], 4.9, rtol=1e-12)
    empty = points_from_masks([np.zeros((h, w), bool)] * 2, [None, None], imgs, viewmats, Kn,
                              np.array([0.0, 1.0]), cfg)
    assert empty["xyz"].shape == (0, 3)


def _opt(model):
    return _optimizer(model, DynamicConfig(), 1.0)


def test_densify_clones_small_splits_large_prunes_and_keeps_adam_state_aligned():
    torch.manual_seed(0)
    xyz = torch.randn(6, 3) * 0.1 + torch.tensor([0, 0, 3.0])
    model = _model(xyz, 0.5, 0.2)
    with torch.no_grad():
        model.params["log_scales"][3:, :3] = math.log(0.5)  # large: split
        model.params["opacity_logits"][5] = -20.0             # transparent: pruned
    opt = _opt(model)
    # fake a step so that Adam has moments to carry
    sum(model.params[k].sum() for k in PARAM_NAMES).backward()
    opt.step()
    marker = opt.state[model.params["sh"]]["exp_avg"].clone()
    ls_before = model.params["log_scales"].detach().clone()
    d = Strategy4D(grow_grad2d=1e-3, grow_scale3d=0.1, prune_scale3d=10.0, cap_max=100, refine_start_iter=0,
                   refine_every=1, generator=torch.Generator().manual_seed(0), times=torch.linspace(0, 1, 5))
    grad = torch.zeros(6, 2)
    grad[[0, 1, 3, 4]] = 1.0  # 0,1 small -> clone; 3,4 large -> split; 2,5 no growth
    done = _refine_now(d, model, opt, grad)
    assert done == {"cloned": 2, "split": 2, "pruned": 1, "relocated": 0, "capped": False, "reset": False}
    assert len(model) == 6 + 2 + 2 - 1
    for k in PARAM_NAMES:
        p = model.params[k]
        assert opt.param_groups[[g["name"] for g in opt.param_groups].index(k)]["params"][0] is p
        st = opt.state[p]
        assert st["exp_avg"].shape == p.shape and st["exp_avg_sq"].shape == p.shape
    ea = opt.state[model.params["sh"]]["exp_avg"]
    assert torch.equal(ea[:3], marker[:3])    # untouched rows keep their moments
    assert torch.all(ea[3:] == 0)             # new rows (clones, split children) start from zero
    ls = model.params["log_scales"].detach()
    # rows: 0, 1, 2 (5 pruned), the clones of 0 and 1, then the two children of 3 and of 4,
    # which shrink by 1.6 in every dimension, time too
    np.testing.assert_allclose(ls[3:5].numpy(), ls_before[0:2].numpy())  # clones are copies
    np.testing.assert_allclose(ls[5:7].numpy(), ls_before[3:5].numpy() - math.log(1.6), rtol=1e-6)
    np.testing.assert_allclose(ls[7:9].numpy(), ls_before[3:5].numpy() - math.log(1.6), rtol=1e-6)


def test_densify_respects_the_cap():
    model = _model(torch.zeros(10, 3) + torch.tensor([0, 0, 3.0]), 0.5, 0.2)
    with torch.no_grad():
        model.params["means"][:, 0] = torch.arange(10.0)  # row i at x = i
    opt = _opt(model)
    d = Strategy4D(grow_grad2d=1e-6, grow_scale3d=1.0, cap_max=13, refine_start_iter=0, refine_every=1,
                   times=torch.linspace(0, 1, 3))
    grad = torch.arange(1, 11, dtype=torch.float32)[:, None].repeat(1, 2)
    done = _refine_now(d, model, opt, grad)
    assert done["cloned"] == 3 and len(model) == 13 and done["capped"]
    assert model.params["means"][10:, 0].tolist() == [7.0, 8.0, 9.0]  # the largest gradients grew


def test_never_visible_gaussians_are_found_and_pruned():
    times = torch.linspace(0, 1, 8)
    model = _model(torch.zeros(3, 3) + torch.tensor([0, 0, 3.0]), torch.tensor([0.5, 5.0, -3.0]), 0.05)
    vis = visible_somewhen(model.params, times)
    assert vis.tolist() == [True, False, False]
    d = Strategy4D(times=times)
    assert d.prune_mask(model.params, d.initialize_state(1.0), step=1).tolist() == [False, True, True]
    from dshgs.errors import DshgsError
    with pytest.raises(DshgsError, match="times"):
        Strategy4D()


def test_visible_somewhen_equals_the_full_table_of_marginals():
    """The nearest-frame rule gives exactly what p(t) at every frame says, on Gaussians whose
    times lie before, inside and after the clip, sharp and wide, at unsorted frame times."""
    g = torch.Generator().manual_seed(3)
    n = 4000
    model = _model(torch.randn(n, 3, generator=g) + torch.tensor([0, 0, 3.0]),
                   torch.rand(n, generator=g) * 1.6 - 0.3, 0.02)
    with torch.no_grad():
        model.params["log_scales"][:, 3] = torch.rand(n, generator=g) * 4 - 6  # time std e^-6 .. e^-2
    times = torch.rand(37, generator=g)
    ref = (model.marginals(times) >= 0.05).any(1)
    got = visible_somewhen(model.params, times)
    assert 0.2 < float(ref.float().mean()) < 0.9  # both kinds present
    assert torch.equal(got, ref)
    assert torch.equal(visible_somewhen(model.params, times[:1]), (model.marginals(times[:1]) >= 0.05).any(1))


def test_demotion_picks_time_invariant_gaussians_and_renders_the_same():
    times = torch.linspace(0, 1, 9)
    xyz = torch.tensor([[0.0, 0, 3], [0.3, 0, 3], [-0.3, 0, 3]])
    model = _model(xyz, torch.tensor([0.5, 0.5, 0.5]), torch.tensor([5.0, 0.05, 5.0]))
    # the third one moves: tilt its time axis into x (a 4D rotation in the x-t plane)
    a = 0.4
    with torch.no_grad():  # q_l = (c, 0, 0, s), q_r = conj: a rotation in the x-t plane
        model.params["q_left"][2] = torch.tensor([math.cos(a / 2), 0, 0, math.sin(a / 2)])
        model.params["q_right"][2] = torch.tensor([math.cos(a / 2), 0, 0, -math.sin(a / 2)])
    p = model.params
    vel = slicing.velocity(p["log_scales"], p["q_left"], p["q_right"])
    assert vel[2].norm() > 0.1 and vel[0].norm() < 1e-6
    inv = time_invariant(model, times, DemoteConfig())
    assert inv.tolist() == [True, False, False]  # long+still / short-lived / long but moving
    layer = to_static(model, torch.tensor([0]), times)
    one = model.subset(torch.tensor([0]))
    for t in (0.0, 0.5, 1.0):
        dyn = render_dynamic(one, t, EYE, K, W, H)
        st = render_static(layer, EYE, K, W, H)
        # p(t) of a sigma_t = 5 Gaussian varies by < 0.5% over the clip
        assert torch.allclose(dyn["color"], st["color"], atol=5e-3)
        assert torch.allclose(dyn["alpha"], st["alpha"], atol=5e-3)


def test_composite_is_eq7_and_joint_mode_matches_alpha_compositing_for_a_front_object():
    c = torch.tensor([[[0.2, 0.1, 0.0]]])
    a = torch.tensor([[[0.25]]])
    s = torch.tensor([[[1.0, 0.5, 0.0]]])
    assert torch.allclose(composite(c, a, s), torch.tensor([[[0.95, 0.475, 0.0]]]))
    # a static wall far away and a dynamic blob in front: joint == alpha composite
    g = torch.Generator().manual_seed(0)
    wall = StaticLayer(torch.cat([torch.rand(300, 2, generator=g) * 6 - 3, torch.full((300, 1), 8.0)], 1),
                       torch.full((300, 3), math.log(0.3)), torch.tensor([[1.0, 0, 0, 0]]).repeat(300, 1),
                       torch.full((300,), 3.0), torch.rand(300, 1, 3, generator=g))
    blob = _model(torch.tensor([[0.0, 0, 3]]), 0.5, 0.3, spatial=0.2)
    st = render_static(wall, EYE, K, W, H)
    dyn = render_dynamic(blob, 0.5, EYE, K, W, H)
    joint = render_joint(blob, 0.5, wall, EYE, K, W, H)
    alpha_mode = composite(dyn["color"], dyn["alpha"], st["color"])
    assert torch.allclose(joint["color"], alpha_mode, atol=2e-3)
    assert torch.allclose(joint["dyn_share"], dyn["alpha"], atol=2e-3)
    # behind the wall the dynamic blob is hidden in joint mode, not in alpha mode
    behind = _model(torch.tensor([[0.0, 0, 12]]), 0.5, 0.3, spatial=0.5)
    j2 = render_joint(behind, 0.5, wall, EYE, K, W, H)
    assert float(j2["dyn_share"].max()) < 0.05
    assert float(render_dynamic(behind, 0.5, EYE, K, W, H)["alpha"].max()) > 0.5


def test_npz_roundtrip_keeps_every_parameter():
    model = _model(torch.randn(7, 3), torch.rand(7), 0.1, sh_degree=2, time_degree=1)
    with torch.no_grad():
        for k in PARAM_NAMES:
            model.params[k] += 0.01 * torch.randn_like(model.params[k])
    back = Gaussians4D.from_npz(model.to_npz())
    for k in PARAM_NAMES:
        assert torch.equal(back.params[k], model.params[k].detach())
    assert (back.sh_degree, back.time_degree) == (2, 1)
    d = model.to_npz()
    assert d["means4d"].shape == (7, 4) and d["sh"].shape == (7, 18, 3)


def test_marginal_multiplies_opacity_and_culls_below_threshold():
    model = _model(torch.tensor([[0.0, 0, 3], [0.5, 0, 3]]), torch.tensor([0.5, 0.9]), 0.1, opacity=0.8)
    s = model.at_time(0.5)
    # the second one: p = exp(-0.5 (0.4 / 0.1)^2) = 3e-4 < 0.05: culled
    assert s["index"].tolist() == [0]
    assert torch.allclose(s["opacities"], torch.tensor([0.8]), atol=1e-6)
    s = model.at_time(0.7)
    p = math.exp(-0.5 * 2 ** 2)
    assert s["index"].tolist() == [0, 1]
    assert torch.allclose(s["opacities"], torch.tensor([0.8 * p, 0.8 * p]), rtol=1e-5)


def test_component_velocities_follow_a_moving_mask():
    from dshgs.gaussians4d.init import component_velocities

    h, w = 40, 80
    Kn = np.array([[50.0, 0, 40], [0, 50.0, 20], [0, 0, 1]])
    F = 5
    times = np.linspace(0, 1, F)
    masks, depth = [], []
    for i in range(F):  # a square sliding right by 4 px per frame at depth 5 in front of 5.0
        m = np.zeros((h, w), bool)
        m[10:20, 10 + 4 * i:20 + 4 * i] = True
        masks.append(m)
        depth.append(np.full((h, w), 5.0))
    imgs = [np.zeros((h, w, 3), np.float32)] * F
    cfg = MaskInitConfig(points_per_frame=100, pixels_per_point=1.0)
    pts = points_from_masks(masks, depth, imgs, np.stack([np.eye(4)] * F), Kn, times, cfg)
    vel = component_velocities(pts, times)
    # 4 px per frame at depth 4.9 (0.98 x 5), focal 50, frames 0.25 apart: 1.568 units / time
    expect = 4 * 4.9 / 50 / 0.25
    np.testing.assert_allclose(vel[:, 0], expect, rtol=0.15)
    assert np.abs(vel[:, 1:]).max() < 0.15 * expect


def _refine_now(strategy, model, opt, grad, width=2, height=2, state=None):
    """One step of `strategy` (refining at every step) after a render of every Gaussian
    whose means2d gradient (pixels) was grad [N,2]."""
    n = len(model)
    means2d = torch.zeros(1, n, 2, requires_grad=True)
    means2d.grad = grad[None].clone()
    info = {"means2d": means2d, "radii": torch.ones(1, n, 2, dtype=torch.int32), "index": torch.arange(n),
            "width": width, "height": height, "n_cameras": 1}
    state = strategy.initialize_state(scene_scale=1.0) if state is None else state
    return strategy.step_post_backward(model.params, opt, state, 1, info)


def test_the_4d_layer_densifies_through_the_3d_engine():
    """Gaussians whose time extent is irrelevant (sharp in time, on a clip with a frame every
    1e-3, so that every split child lands next to a frame): the 4D layer clones, splits,
    prunes and caps the same rows as the 3D Gaussians, in the same order, on the same
    schedule; only the split samples differ (drawn in 4D). prune_scale3d is out of reach:
    the 4D layer prunes sizes from the start, the 3D one after its first opacity reset."""
    n, small = 6, [True, True, True, False, False, True]
    xyz = torch.arange(1, n + 1, dtype=torch.float32)[:, None].repeat(1, 3) + torch.tensor([0, 0, 3.0])
    log_s = torch.tensor([math.log(0.001) if s else math.log(0.5) for s in small])
    logits = torch.tensor([0.0, 0.0, -10.0, 0.0, 0.0, 2.0])  # 2: transparent
    m3 = GaussianModel({"means": xyz.clone(), "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                        "scales": log_s[:, None].repeat(1, 3), "opacities": logits.clone(),
                        "sh0": torch.arange(n, dtype=torch.float32)[:, None, None].repeat(1, 1, 3),
                        "shN": torch.zeros(n, 0, 3)}, 0)
    m4 = _model(xyz, 0.5, 0.01)
    with torch.no_grad():
        m4.params["log_scales"][:, :3] = log_s[:, None]
        m4.params["opacity_logits"][:] = logits
        m4.params["sh"][:, 0, 0] = torch.arange(n, dtype=torch.float32)
    grad = torch.zeros(n, 2)
    grad[[0, 1, 3, 4, 5], 0] = torch.tensor([5e-4, 1e-6, 4e-4, 3e-4, 2e-4])  # x W/2 = 50 -> NDC
    common = dict(grow_grad2d=2e-4, prune_scale3d=10.0, refine_start_iter=0, refine_every=1,
                  reset_every=10_000, cap_max=8)
    done3 = _refine_now(DefaultStrategy(**common), m3, m3.make_optimizers(1.0), grad, width=100, height=50)
    done4 = _refine_now(Strategy4D(**common, times=torch.linspace(0, 1, 1001)), m4, _opt(m4), grad,
                        width=100, height=50)
    # 0, 3, 4, 5 want to grow, the cap leaves room for the largest two: 0 (small: cloned) and
    # 3 (large: split); 2 is pruned
    assert done3 == done4 == {"cloned": 1, "split": 1, "pruned": 1, "relocated": 0, "capped": True,
                              "reset": False}
    rows = [0, 1, 4, 5, 0, 3, 3]  # the others, the clone, the two children
    assert m3.params["sh0"][:, 0, 0].tolist() == m4.params["sh"][:, 0, 0].tolist() == rows
    assert Strategy4D.refines_at is DefaultStrategy.refines_at  # one schedule rule
    from dshgs.static.config import StaticConfig
    from dshgs.static.train import make_strategy as static_strategy
    st = static_strategy(StaticConfig(densify_start=100, densify_every=100, densify_epochs=0,
                                      densify_until=1.0), 1000, 10)
    dyn = make_strategy(DynamicConfig(refine_start=100, refine_every=100), torch.linspace(0, 1, 7), 10**5, 1000)
    assert [s for s in range(1000) if st.refines_at(s)] == [s for s in range(1000) if dyn.refines_at(s)] \
        == [200, 300, 400, 500, 600, 700, 800, 900]
