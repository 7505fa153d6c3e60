"""Gaussian model: init from points, activations, learning rates, SH, checkpoints."""
from __future__ import annotations

import math

import pytest
import torch

from dshgs.raster import sh as shmod
from dshgs.gaussians.model import GaussianModel, knn_mean_distance, load_checkpoint, save_checkpoint


def test_knn_distance_on_a_grid():
    # unit grid: the 3 nearest neighbours of an interior point are all at distance 1
    g = torch.stack(torch.meshgrid(*[torch.arange(4.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    d = knn_mean_distance(g)
    assert torch.allclose(d, torch.ones_like(d))
    # two points far from a third: RMS of the 3 NN distances with only 2 others -> k=2
    d = knn_mean_distance(torch.tensor([[0.0, 0, 0], [3.0, 0, 0], [0, 4.0, 0]]))
    assert d[0].item() == pytest.approx(math.sqrt((9 + 16) / 2))


def test_init_from_points():
    pts = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    rgb = torch.tensor([[255, 0, 0], [0, 255, 0], [0, 0, 255], [128, 128, 128]], dtype=torch.uint8)
    m = GaussianModel.from_points(pts, rgb, sh_degree=2)
    assert torch.allclose(m.opacities, torch.full((4,), 0.1))
    assert torch.equal(m.params["quats"], torch.tensor([[1.0, 0, 0, 0]]).repeat(4, 1))
    assert m.params["shN"].shape == (4, 8, 3) and (m.params["shN"] == 0).all()
    # the colours, kept one 8-bit step inside (0, 1): off the renderer's clamp, where a black or
    # a white start would get no gradient
    want = (rgb.float() / 255).clamp(1 / 255, 254 / 255)
    assert torch.allclose(shmod.sh_to_rgb(m.params["sh0"][:, 0]), want, atol=1e-6)
    # origin's 3 NN are at distance 1
    assert m.scales[0].tolist() == pytest.approx([1.0] * 3)


def test_learning_rates_and_schedule():
    m = GaussianModel.from_points(torch.randn(10, 3))
    opts = m.make_optimizers(scene_extent=5.0)
    lr = {k: o.param_groups[0]["lr"] for k, o in opts.items()}
    assert lr == pytest.approx({"means": 1.6e-4 * 5, "sh0": 2.5e-3, "shN": 2.5e-3 / 20,
                                "opacities": 0.05, "scales": 5e-3, "quats": 1e-3})
    assert GaussianModel.means_lr(0, 30000, 5.0) == pytest.approx(1.6e-4 * 5)
    assert GaussianModel.means_lr(30000, 30000, 5.0) == pytest.approx(1.6e-6 * 5)
    assert GaussianModel.means_lr(15000, 30000, 5.0) == pytest.approx(1.6e-5 * 5)
    assert [GaussianModel.sh_degree_at(s, 3) for s in (0, 999, 1000, 2500, 9999)] == [0, 0, 1, 2, 3]


def test_sh_matches_closed_form():
    """Against the real SH written from their definitions (Y_lm with the 3DGS signs)."""
    g = torch.Generator().manual_seed(1)
    d = torch.nn.functional.normalize(torch.randn(50, 3, generator=g, dtype=torch.float64), dim=-1)
    x, y, z = d.unbind(-1)
    pi = math.pi
    Y = [0.5 / math.sqrt(pi) + 0 * x,
         -math.sqrt(3 / (4 * pi)) * y, math.sqrt(3 / (4 * pi)) * z, -math.sqrt(3 / (4 * pi)) * x,
         0.5 * math.sqrt(15 / pi) * x * y, -0.5 * math.sqrt(15 / pi) * y * z,
         0.25 * math.sqrt(5 / pi) * (3 * z * z - 1), -0.5 * math.sqrt(15 / pi) * x * z,
         0.25 * math.sqrt(15 / pi) * (x * x - y * y),
         -0.25 * math.sqrt(35 / (2 * pi)) * y * (3 * x * x - y * y),
         0.5 * math.sqrt(105 / pi) * x * y * z,
         -0.25 * math.sqrt(21 / (2 * pi)) * y * (5 * z * z - 1),
         0.25 * math.sqrt(7 / pi) * z * (5 * z * z - 3),
         -0.25 * math.sqrt(21 / (2 * pi)) * x * (5 * z * z - 1),
         0.25 * math.sqrt(105 / pi) * z * (x * x - y * y),
         -0.25 * math.sqrt(35 / (2 * pi)) * x * (x * x - 3 * y * y)]
    for k in range(16):
        coeffs = torch.zeros(50, 16, 3, dtype=torch.float64)
        coeffs[:, k, 1] = 1.0
        deg = int(math.isqrt(k))
        val = shmod.eval_sh(3, coeffs, d * 2.5)[:, 1]  # direction need not be unit
        assert torch.allclose(val, Y[k], atol=1e-12), k
        assert torch.allclose(shmod.eval_sh(deg, coeffs, d)[:, 1], Y[k], atol=1e-12), k


def test_checkpoint_round_trip(tmp_path):
    m = GaussianModel.from_points(torch.randn(20, 3), sh_degree=1)
    opts = m.make_optimizers(2.0)
    loss = sum(p.square().sum() for p in m.params.values())
    loss.backward()
    for o in opts.values():
        o.step()
    path = save_checkpoint(tmp_path / "ck.pt", m, opts, {"grad2d": torch.ones(20), "scene_scale": 2.0}, step=7)
    m2, opts2, st, step = load_checkpoint(path, scene_extent=2.0)
    assert step == 7 and st["scene_scale"] == 2.0 and torch.equal(st["grad2d"], torch.ones(20))
    for k in m.params:
        assert torch.equal(m.params[k], m2.params[k])
        a = opts[k].state[m.params[k]]["exp_avg_sq"]
        b = opts2[k].state[m2.params[k]]["exp_avg_sq"]
        assert torch.equal(a, b)


def test_a_black_start_still_learns_its_colour():
    """A point coloured 0 (COLMAP's colour when none was extracted) must not start on the
    renderer's clamp max(SH + 0.5, 0), where the colour's gradient is 0 for good."""
    from dshgs.raster.sh import eval_sh

    m = GaussianModel.from_points(torch.zeros(1, 3), torch.zeros(1, 3, dtype=torch.uint8), sh_degree=0)
    sh0 = m.params["sh0"].detach().clone().requires_grad_(True)
    colour = torch.clamp_min(eval_sh(0, sh0, torch.tensor([[0.0, 0.0, 1.0]])) + 0.5, 0.0)
    (colour - 0.5).pow(2).sum().backward()
    assert float(colour.min()) > 0 and bool((sh0.grad.abs() > 0).all())
