"""Numerical stability of the cpu backend: extreme inputs give finite outputs and
gradients, and sane images (both the compiled kernel and the PyTorch fallback)."""
from __future__ import annotations

import math

import pytest
import torch

from dshgs.raster import cpu_ext, rasterize

W, H = 32, 24


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(params=["cpp", "torch"])
def impl(request, monkeypatch):
    if request.param == "cpp" and cpu_ext.load() is None:
        pytest.fail(f"compiled kernel did not build: {cpu_ext.failure_reason()}")
    monkeypatch.setenv("DSHGS_RASTER", request.param)
    return request.param


def base_scene(N=20, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(N, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 2.0])
    quats = torch.randn(N, 4, generator=g)
    log_scales = torch.full((N, 3), math.log(0.05))
    logits = torch.zeros(N)
    colors = torch.rand(N, 3, generator=g)
    return means, quats, log_scales, logits, colors


K = torch.tensor([[[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]]])
VM = torch.eye(4)[None]


def render_and_grad(means, quats, log_scales, logits, colors, width=W, height=H, Ks=K, **kw):
    leaves = [t.clone().requires_grad_() for t in (means, quats, log_scales, logits, colors)]
    m, q, ls, lo, c = leaves
    out, alpha, meta = rasterize(m, q, torch.exp(ls), torch.sigmoid(lo), c, VM, Ks, width,
                                 height, backgrounds=torch.full((1, 3), 0.25), **kw)
    (out.square().sum() + alpha.sum()).backward()
    for t in [out, alpha, meta["means2d"]] + [x.grad for x in leaves]:
        assert torch.isfinite(t).all(), "non-finite output or gradient"
    assert (alpha >= 0).all() and (alpha <= 1).all()
    assert (out >= 0).all() and (out <= 1 + 1e-5).all()  # colours in [0,1], bg 0.25
    return out, alpha, meta, leaves


def test_tiny_and_huge_scales(impl):
    means, quats, ls, lo, c = base_scene()
    ls[:10] = math.log(1e-8)
    ls[10:] = math.log(1e3)
    out, alpha, meta, _ = render_and_grad(means, quats, ls, lo, c)
    assert alpha.min() > 0.4  # huge Gaussians cover everything


def test_tiny_scale_is_the_low_pass_filter(impl):
    """A point-like Gaussian on a pixel centre is the eps2d = 0.3 px^2 filter itself:
    alpha = o at that pixel and o exp(-0.5 / 0.3) at its 4-neighbours."""
    x = (15.5 - W / 2) / 30.0 * 2.0  # projects to u = 15.5 (centre of pixel 15)
    y = (11.5 - H / 2) / 30.0 * 2.0
    out, alpha, meta, _ = render_and_grad(
        torch.tensor([[x, y, 2.0]]), torch.tensor([[1.0, 0, 0, 0]]),
        torch.full((1, 3), math.log(1e-8)), torch.tensor([0.0]), torch.tensor([[1.0, 1, 1]]))
    a = alpha[0, ..., 0]
    assert a[11, 15].item() == pytest.approx(0.5, rel=1e-5)
    for yy, xx in [(10, 15), (12, 15), (11, 14), (11, 16)]:
        assert a[yy, xx].item() == pytest.approx(0.5 * math.exp(-0.5 / 0.3), rel=1e-4)


def test_behind_camera_and_straddling_near_plane(impl):
    means, quats, ls, lo, c = base_scene()
    means[:5, 2] = -1.0          # behind
    means[5:10, 2] = 0.0         # in the camera centre plane
    means[10:15, 2] = 0.0101     # just in front of near=0.01
    ls[10:15] = math.log(0.5)    # large: straddles the near plane
    out, alpha, meta, leaves = render_and_grad(means, quats, ls, lo, c)
    assert (meta["radii"][0, :10] == 0).all()
    assert (leaves[0].grad[:10] == 0).all()


def test_nearly_zero_quaternions(impl):
    means, quats, ls, lo, c = base_scene()
    quats[:10] = 1e-20
    quats[10:15] = 0.0
    quats[15:] *= 1e-9
    render_and_grad(means, quats, ls, lo, c)


def test_saturated_logits(impl):
    means, quats, ls, lo, c = base_scene()
    lo[:10] = 30.0
    lo[10:] = -30.0
    out, alpha, meta, leaves = render_and_grad(means, quats, ls, lo, c)
    assert alpha.max() > 0.9
    assert (meta["radii"][0, 10:] == 0).all()  # opacity < 1/255: never visible


def test_points_far_away(impl):
    means, quats, ls, lo, c = base_scene()
    means[:, 2] = 1e4
    ls[:] = math.log(20.0)
    out, alpha, meta, _ = render_and_grad(means, quats, ls, lo, c)
    assert alpha.max() > 0


def test_single_gaussian_covering_image(impl):
    out, alpha, meta, _ = render_and_grad(torch.tensor([[0.0, 0.0, 1.0]]),
                                          torch.tensor([[1.0, 0, 0, 0]]),
                                          torch.full((1, 3), math.log(10.0)),
                                          torch.tensor([5.0]), torch.tensor([[0.2, 0.4, 0.6]]))
    # opacity sigmoid(5) = 0.9933 clamps to alpha 0.99 everywhere
    assert torch.allclose(alpha, torch.full_like(alpha, 0.99), atol=1e-4)
    expect = 0.99 * torch.tensor([0.2, 0.4, 0.6]) + 0.01 * 0.25
    assert torch.allclose(out[0], expect.expand_as(out[0]), atol=1e-4)


def test_no_gaussians(impl):
    z = torch.zeros
    out, alpha, meta = rasterize(z(0, 3), z(0, 4), z(0, 3), z(0), z(0, 3), VM, K, W, H,
                                 backgrounds=torch.ones(1, 3))
    assert out.shape == (1, H, W, 3) and (out == 1).all() and (alpha == 0).all()


def test_one_gaussian_and_one_pixel(impl):
    out, alpha, meta, leaves = render_and_grad(
        torch.tensor([[0.0, 0.0, 2.0]]), torch.tensor([[1.0, 0, 0, 0]]),
        torch.full((1, 3), math.log(0.05)), torch.tensor([0.0]), torch.tensor([[1.0, 0, 0]]),
        width=1, height=1, Ks=torch.tensor([[[30.0, 0, 0.5], [0, 30.0, 0.5], [0, 0, 1]]]))
    assert out.shape == (1, 1, 1, 3)
    assert alpha.item() == pytest.approx(0.5, abs=1e-6)  # at its centre: alpha = opacity
    assert leaves[3].grad.abs().item() > 0
