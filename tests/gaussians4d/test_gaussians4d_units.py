"""4D Gaussian building blocks (gaussians4d/): init under masks, densify/prune, demotion,
the time marginal, the npz round trip, compositing."""
from __future__ import annotations

import math

import numpy as np
import torch

from dshgs.gaussians4d import slicing
from dshgs.gaussians4d.demote import DemoteConfig, time_invariant, to_static
from dshgs.gaussians4d.densify import Densifier4D, DensifyConfig, visible_somewhen
from dshgs.gaussians4d.init import MaskInitConfig, points_from_masks
from dshgs.gaussians4d.model import PARAM_NAMES, Gaussians4D
from dshgs.gaussians4d.render import composite, render_dynamic, render_joint, render_static
from dshgs.gaussians4d.static_layer import StaticLayer
from dshgs.dynamic.train import DynamicConfig, _optimizer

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
    d = Densifier4D(DensifyConfig(grad2d=1e-3, grow_scale3d=0.1, prune_scale3d=10.0,
                                  max_gaussians=100), scene_extent=1.0)
    d.reset(6, model.device)
    grad = torch.zeros(6, 2)
    grad[[0, 1, 3, 4]] = 1.0  # 0,1 small -> clone; 3,4 large -> split; 2,5 no growth
    d.accumulate(grad, torch.ones(6, 2, dtype=torch.int32), torch.arange(6), 2, 2)
    info = d.refine(model, opt, torch.linspace(0, 1, 5))
    assert info == {"cloned": 2, "split": 2, "pruned": 1, "capped": False}
    assert len(model) == 6 + 2 + 2 - 1
    for k in PARAM_NAMES:
        p = model.params[k]
        assert opt.param_groups[[g["name"] for g in opt.param_groups].index(k)]["params"][0] is p
        st = opt.state[p]
        assert st["exp_avg"].shape == p.shape and st["exp_avg_sq"].shape == p.shape
    ea = opt.state[model.params["sh"]]["exp_avg"]
    assert torch.equal(ea[:3], marker[:3])    # untouched rows keep their moments
    assert torch.all(ea[5:] == 0)             # new rows start from zero
    ls = model.params["log_scales"].detach()
    # split: the original and its new sample both shrink by 1.6
    np.testing.assert_allclose(ls[3:5].numpy(), ls_before[3:5].numpy() - math.log(1.6), rtol=1e-6)
    np.testing.assert_allclose(ls[7:9].numpy(), ls_before[3:5].numpy() - math.log(1.6), rtol=1e-6)
    np.testing.assert_allclose(ls[5:7].numpy(), ls_before[0:2].numpy())  # clones are copies


def test_densify_respects_the_cap():
    model = _model(torch.zeros(10, 3) + torch.tensor([0, 0, 3.0]), 0.5, 0.2)
    opt = _opt(model)
    d = Densifier4D(DensifyConfig(grad2d=1e-6, grow_scale3d=1.0, max_gaussians=13), 1.0)
    d.reset(10, model.device)
    grad = torch.arange(1, 11, dtype=torch.float32)[:, None].repeat(1, 2)
    d.accumulate(grad, torch.ones(10, 2, dtype=torch.int32), torch.arange(10), 2, 2)
    info = d.refine(model, opt, torch.linspace(0, 1, 3))
    assert info["cloned"] == 3 and len(model) == 13 and info["capped"]


def test_never_visible_gaussians_are_found_and_pruned():
    times = torch.linspace(0, 1, 8)
    model = _model(torch.zeros(3, 3) + torch.tensor([0, 0, 3.0]), torch.tensor([0.5, 5.0, -3.0]), 0.05)
    vis = visible_somewhen(model, times)
    assert vis.tolist() == [True, False, False]
    d = Densifier4D(DensifyConfig(), 1.0)
    assert d.keep_mask(model, times).tolist() == [True, False, False]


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
    got = visible_somewhen(model, times)
    assert 0.2 < float(ref.float().mean()) < 0.9  # both kinds present
    assert torch.equal(got, ref)
    assert torch.equal(visible_somewhen(model, times[:1]), (model.marginals(times[:1]) >= 0.05).any(1))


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


