"""Densification strategy on hand-made cases: clone, split, prune, reset, cap."""
from __future__ import annotations

import math

import pytest
import torch

from dshgs.errors import DshgsError
from dshgs.gaussians.model import GaussianModel
from dshgs.gaussians.strategy import DefaultStrategy


def make(n_small=2, n_large=2):
    n = n_small + n_large
    means = torch.arange(1, n + 1, dtype=torch.float32)[:, None].repeat(1, 3)
    scales = torch.tensor([math.log(0.001)] * n_small + [math.log(0.5)] * n_large)[:, None].repeat(1, 3)
    m = GaussianModel({"means": means, "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                       "scales": scales, "opacities": torch.zeros(n),
                       "sh0": torch.arange(n, dtype=torch.float32)[:, None, None].repeat(1, 1, 3),
                       "shN": torch.zeros(n, 0, 3)}, 0)
    return m, m.make_optimizers(1.0)


def fake_info(grad_xy, n, width=100, height=50):
    means2d = torch.zeros(1, n, 2, requires_grad=True)
    means2d.grad = grad_xy[None].clone()
    radii = torch.full((1, n, 2), 3, dtype=torch.int32)
    return {"means2d": means2d, "radii": radii, "width": width, "height": height, "n_cameras": 1}


def step_with_adam(m, opts):
    loss = sum(p.square().sum() for p in m.params.values())
    loss.backward()
    for o in opts.values():
        o.step()
        o.zero_grad()


def test_clone_small_split_large_with_adam_state():
    m, opts = make()
    step_with_adam(m, opts)
    strat = DefaultStrategy(refine_start_iter=0, refine_every=1, reset_every=10_000)
    state = strat.initialize_state(scene_scale=1.0)
    # pixel grads: NDC grad = pixel grad * W/2 -> (1e-5 * 50) = 5e-4 > 2e-4 for 0 and 2
    g = torch.zeros(4, 2)
    g[0, 0] = 1e-5
    g[2, 0] = 1e-5
    g[1, 0] = 1e-6  # below threshold
    before = m.params["sh0"][:, 0, 0].detach().clone()
    scale2 = m.params["scales"][2].detach().clone()
    done = strat.step_post_backward(m.params, opts, state, step=1, info=fake_info(g, 4))
    assert done["cloned"] == 1 and done["split"] == 1 and done["pruned"] == 0
    p = m.params
    assert len(p["means"]) == 4 + 1 + 1  # +1 clone, split: 1 -> 2
    # order: untouched [0,1,3], then the clone of 0, then 2 children of 2
    assert torch.equal(p["sh0"][:, 0, 0], before[[0, 1, 3, 0, 2, 2]])
    assert torch.allclose(p["scales"][-2:], (scale2 - math.log(1.6)).expand(2, 3))
    assert torch.equal(p["means"][3], p["means"][0])
    # Adam moments: carried for kept rows, zero for new ones; optimizer holds new params
    st = opts["means"].state[p["means"]]
    assert st["exp_avg"].shape == (6, 3)
    assert (st["exp_avg"][3:] == 0).all() and (st["exp_avg"][:3] != 0).all()
    assert opts["means"].param_groups[0]["params"][0] is p["means"]
    assert state["grad2d"].shape == (6,) and (state["grad2d"] == 0).all()


def test_prune_low_opacity_and_huge():
    m, opts = make()
    m.params["opacities"].data[1] = -10.0  # sigmoid ~ 4.5e-5 < 0.005
    m.params["scales"].data[3] = math.log(5.0)  # > 0.1 * scene_scale, after a reset
    strat = DefaultStrategy(refine_start_iter=0, refine_every=1, reset_every=5)
    state = strat.initialize_state(scene_scale=10.0)  # prune scale > 1.0
    done = strat.step_post_backward(m.params, opts, state, step=7, info=fake_info(torch.zeros(4, 2), 4))
    assert done["pruned"] == 2
    assert m.params["sh0"][:, 0, 0].tolist() == [0, 2]


def test_opacity_reset_and_cap():
    m, opts = make(n_small=4, n_large=0)
    m.params["opacities"].data[:] = 3.0
    strat = DefaultStrategy(refine_start_iter=0, refine_every=1, reset_every=2, cap_max=5)
    state = strat.initialize_state()
    g = torch.zeros(4, 2)
    g[:, 1] = torch.tensor([1e-4, 3e-4, 2e-4, 5e-5])  # all above threshold (x H/2 = 25)
    done = strat.step_post_backward(m.params, opts, state, step=2, info=fake_info(g, 4))
    assert done["cloned"] == 1 and done["capped"] and done["reset"]  # cap 5: only the highest-grad one
    assert m.params["sh0"][:, 0, 0].tolist() == [0, 1, 2, 3, 1]
    assert torch.allclose(torch.sigmoid(m.params["opacities"]), torch.full((5,), 0.01))


def test_grad_weight_and_visibility():
    m, opts = make()
    strat = DefaultStrategy(refine_start_iter=10)
    state = strat.initialize_state()
    g = torch.full((4, 2), 1e-5)
    info = fake_info(g, 4)
    info["radii"][0, 3] = 0  # not visible: does not count
    info["grad_weight"] = torch.tensor([[1.0, 0.0, 0.5, 1.0]])
    strat.step_post_backward(m.params, opts, state, step=1, info=info)
    norm = math.hypot(1e-5 * 50, 1e-5 * 25)
    assert state["count"].tolist() == [1.0, 0.0, 0.5, 0.0]
    assert torch.allclose(state["grad2d"], torch.tensor([norm, 0, 0.5 * norm, 0]))


def test_at_the_cap_the_least_opaque_make_room_for_those_that_want_to_grow():
    m, opts = make(n_small=6, n_large=0)
    # opacities (sigmoid): 0 and 1 want to grow; 4 and 5 are the faintest; 2 and 3 opaque
    m.params["opacities"].data[:] = torch.tensor([0.0, 0.0, 4.0, 3.0, -3.0, -2.0])
    step_with_adam(m, opts)  # moments to carry (one 0.05 step keeps the order)
    before = m.params["sh0"][:, 0, 0].detach().clone()
    g = torch.zeros(6, 2)
    g[:2, 0] = 1e-5  # above the threshold (x W/2 = 5e-4)
    strat = DefaultStrategy(refine_start_iter=0, refine_every=1, reset_every=10_000, cap_max=6,
                            relocate_frac=0.5)
    done = strat.step_post_backward(m.params, opts, strat.initialize_state(), step=1, info=fake_info(g, 6))
    assert done == {"cloned": 2, "split": 0, "pruned": 0, "relocated": 2, "capped": False, "reset": False}
    # 4 and 5 retired, 0 and 1 cloned: the count stays at the cap
    assert torch.equal(m.params["sh0"][:, 0, 0], before[[0, 1, 2, 3, 0, 1]])
    st = opts["opacities"].state[m.params["opacities"]]
    assert st["exp_avg"].shape == (6,) and torch.all(st["exp_avg"][4:] == 0)  # new rows: fresh moments
    assert opts["opacities"].param_groups[0]["params"][0] is m.params["opacities"]


def test_relocation_is_bounded_by_its_fraction_and_off_by_default():
    for frac, cloned in ((0.0, 0), (1 / 6, 1)):
        m, opts = make(n_small=6, n_large=0)
        m.params["opacities"].data[:] = torch.tensor([0.0, 0.0, 4.0, 3.0, -3.0, -2.0])
        g = torch.zeros(6, 2)
        g[:2, 0] = 1e-5
        strat = DefaultStrategy(refine_start_iter=0, refine_every=1, reset_every=10_000, cap_max=6,
                                relocate_frac=frac)
        done = strat.step_post_backward(m.params, opts, strat.initialize_state(), step=1,
                                        info=fake_info(g, 6))
        assert (done["cloned"], done["relocated"], len(m.params["means"])) == (cloned, cloned, 6)


def test_a_schedule_without_a_period_is_refused():
    with pytest.raises(DshgsError, match="refine_every"):
        DefaultStrategy(refine_every=0)
