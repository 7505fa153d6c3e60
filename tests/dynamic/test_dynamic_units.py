"""Stage 06 building blocks: init under masks, densify/prune, demotion, losses, compositing."""
from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from dshgs.gaussians4d import slicing
from dshgs.gaussians4d.demote import DemoteConfig, time_invariant, to_static
from dshgs.gaussians4d.densify import Densifier4D, DensifyConfig, visible_somewhen
from dshgs.gaussians4d.init import MaskInitConfig, points_from_masks
from dshgs.gaussians4d.model import PARAM_NAMES, Gaussians4D
from dshgs.gaussians4d.render import composite, render_dynamic, render_joint, render_static
from dshgs.gaussians4d.static_layer import StaticLayer
from dshgs.dynamic.train import DynamicConfig, _optimizer, background_loss

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[2]
K = torch.tensor([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
EYE = torch.eye(4)
W, H = 64, 48


def _model(xyz, t, time_std, rgb=(0.8, 0.2, 0.1), spatial=0.05, opacity=0.9, **kw):
    xyz = torch.as_tensor(xyz, dtype=torch.float32).reshape(-1, 3)
    n = xyz.shape[0]
    return Gaussians4D.from_points(xyz, torch.as_tensor(t, dtype=torch.float32).expand(n),
                                   torch.tensor(rgb).expand(n, 3), spatial, time_std,
                                   opacity=opacity, **kw)


def test_stage_params_match_config_and_module_import_is_light():
    spec = "import importlib.util, sys; s = importlib.util.spec_from_file_location('st', " \
           "'stages/06_dynamic/stage.py'); m = importlib.util.module_from_spec(s); " \
           "s.loader.exec_module(m); print('torch' in sys.modules, sorted(m.PARAMS) == sorted(m.PARAMS))"
    out = subprocess.run([sys.executable, "-c", spec], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[0] == "False", "stage.py must not import torch at module level"
    import importlib.util
    s = importlib.util.spec_from_file_location("st06", REPO / "stages/06_dynamic/stage.py")
    m = importlib.util.module_from_spec(s)
    s.loader.exec_module(m)
    cfg = asdict(DynamicConfig())
    assert m.PARAMS == cfg
    for k, v in m.PARAMS.items():  # the default's type is the schema: same types as the config
        assert type(v) is type(cfg[k]), k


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


def test_background_loss_is_minus_log_one_minus_alpha_outside_masks():
    a = torch.full((4, 5, 1), 0.5)
    a[0, 0, 0] = 1.0  # fully opaque outside the mask: clamped, finite
    mask = torch.zeros(4, 5, dtype=torch.bool)
    mask[2:, :] = True  # inside the mask: ignored
    a[2:, :] = 0.9
    a.requires_grad_(True)
    loss = background_loss(a, mask, 0.99)
    ref = (9 * -math.log(0.5) + -math.log(0.01)) / 10
    assert abs(float(loss.detach()) - ref) < 1e-6
    loss.backward()
    assert torch.isfinite(a.grad).all() and torch.all(a.grad[2:] == 0)
    assert float(background_loss(a, torch.ones(4, 5, dtype=torch.bool), 0.99).detach()) == 0.0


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


@pytest.mark.parametrize("visible_adam", [False, True])
def test_training_resumes_from_a_checkpoint_to_the_same_model(tmp_path, visible_adam):
    """Kill a run after its checkpoint at step 10, resume it: the same model as a run that
    was never interrupted (one thread: the CPU path is deterministic), with either optimiser
    (VisibleAdam's moments go through densification, demotion and the checkpoint too)."""
    import logging

    from dshgs.pipeline.store import Checkpoint
    from dshgs.dynamic.train import train_dynamic
    from dshgs.dynamic.training_views import DynamicScene
    from dshgs.train.cameras import Normalization

    F, h, w = 4, 24, 32
    Kn = torch.tensor([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    g = torch.Generator().manual_seed(0)
    images = torch.rand(F, h, w, 3, generator=g) * 0.2
    masks = torch.zeros(F, h, w, dtype=torch.bool)
    for i in range(F):
        masks[i, 8:16, 6 + 3 * i:14 + 3 * i] = True
        images[i][masks[i]] = torch.tensor([0.9, 0.3, 0.1])
    wall = StaticLayer(torch.cat([torch.rand(400, 2, generator=g) * 4 - 2, torch.full((400, 1), 4.0)], 1),
                       torch.full((400, 3), math.log(0.08)), torch.tensor([[1.0, 0, 0, 0]]).repeat(400, 1),
                       torch.full((400,), 2.0), (torch.rand(400, 1, 3, generator=g) - 0.5))
    scene = DynamicScene(images, masks, torch.eye(4).repeat(F, 1, 1), torch.ones(F, dtype=torch.bool),
                         Kn, w, h, w, h, Kn.clone(), torch.linspace(0, 1, F),
                         Normalization(np.zeros(3), 1.0))
    cfg = DynamicConfig(iterations=24, refine_start=5, refine_every=5, refine_stop=20,
                        demote_at=0.5, init_points_per_frame=30, log_every=4, visible_adam=visible_adam)
    log = logging.getLogger("test")
    ref = train_dynamic(scene, wall, cfg, log)

    class Killed(Exception):
        pass

    def dies_after(n):
        def progress(it, total=None, desc=None):
            for k, x in enumerate(it):
                if k == n:
                    raise Killed
                yield x
        return progress

    ck = Checkpoint(tmp_path, every=10)  # mid-epoch (4 frames): the frame order must be restored
    with pytest.raises(Killed):
        train_dynamic(scene, wall, cfg, log, progress=dies_after(13), checkpoint=ck)
    assert ck.load()[1] == 10
    res = train_dynamic(scene, wall, cfg, log, checkpoint=ck)
    assert len(res.model) == len(ref.model) > 0
    for k in PARAM_NAMES:
        assert torch.allclose(res.model.params[k], ref.model.params[k], atol=1e-6), k
    assert res.curves["step"] == ref.curves["step"]
    assert np.allclose(res.curves["loss"], ref.curves["loss"], atol=1e-6)


def test_initial_samples_are_thinned_to_max_gaussians_with_their_velocities():
    import logging

    from dshgs.dynamic.train import _at_most

    n = 10
    pts = {"xyz": np.arange(3 * n, dtype=float).reshape(n, 3), "t": np.linspace(0, 1, n),
           "rgb": np.zeros((n, 3)), "depth": np.ones(n), "spacing": np.full(n, 0.1),
           "frame": np.arange(n), "component": np.arange(n)}
    vel = torch.arange(3 * n, dtype=torch.float32).reshape(n, 3)
    out, v = _at_most(pts, vel, 4, seed=0, log=logging.getLogger("t"))
    assert len(out["xyz"]) == 4 and v.shape == (4, 3)
    rows = (out["xyz"][:, 0] / 3).astype(int)  # which samples were kept
    assert np.array_equal(v[:, 0].numpy(), 3 * rows) and np.array_equal(out["frame"], rows)
    np.testing.assert_allclose(out["spacing"], 0.1 * math.sqrt(10 / 4))
    same, v2 = _at_most(pts, vel, 10, seed=0, log=logging.getLogger("t"))
    assert same is pts and v2 is vel


def test_static_renders_are_the_float_render_rounded_to_bytes():
    """06 keeps the frozen static render of every frame as uint8 (a quarter of float32 on a
    long clip): each value is the float composite over the background rounded, so it is
    within 0.5/255 of it, and static_frame gives it back as float32."""
    from dshgs.dynamic.training_views import DynamicScene
    from dshgs.dynamic.train import static_frame, static_renders
    from dshgs.train.cameras import Normalization

    g = torch.Generator().manual_seed(0)
    wall = StaticLayer(torch.cat([torch.rand(300, 2, generator=g) * 2 - 1, torch.full((300, 1), 3.0)], 1),
                       torch.full((300, 3), math.log(0.06)), torch.tensor([[1.0, 0, 0, 0]]).repeat(300, 1),
                       torch.full((300,), 1.0), (torch.rand(300, 1, 3, generator=g) - 0.5))
    F = 2
    scene = DynamicScene(torch.zeros(F, H, W, 3, dtype=torch.uint8), torch.zeros(F, H, W, dtype=torch.bool),
                         EYE.repeat(F, 1, 1), torch.ones(F, dtype=torch.bool), K, W, H, W, H, K.clone(),
                         torch.linspace(0, 1, F), Normalization(np.zeros(3), 1.0),
                         background=torch.tensor([0.2, 0.4, 0.6]))
    cols, depth = static_renders(wall, scene, "cpu")
    assert cols.dtype == torch.uint8 and cols.shape == (F, H, W, 3) and depth.shape == (F, H, W)
    r = render_static(wall, EYE, K, W, H, "cpu")
    ref = (r["color"] + (1 - r["alpha"]) * scene.background).clamp(0, 1)
    got = static_frame(cols, 1, "cpu")
    assert got.dtype == torch.float32
    assert float((got - ref).abs().max()) <= 0.5 / 255 + 1e-6
    assert float(r["alpha"].min()) < 0.5 < float(r["alpha"].max())  # wall and background both seen
    assert torch.allclose(depth[1], r["depth"].reshape(H, W))
    assert scene.image(0).dtype == torch.float32 and float(scene.image(0).max()) == 0.0
