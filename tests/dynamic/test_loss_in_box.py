"""Stage 06's loss on the dynamic layer's footprint (dynamic/loss.photometric_loss_in_box):
the same gradient as the full-image loss, exactly, at a fraction of the pixels."""
from __future__ import annotations

import pytest
import torch

from dshgs.gaussians4d.model import Gaussians4D
from dshgs.gaussians4d.render import composite, render_dynamic
from dshgs.dynamic.loss import footprint_box, photometric_loss_in_box
from dshgs.train.losses import photometric_loss

H, W = 40, 56


def _layer(box, dtype=torch.float64, seed=0):
    """The box's premultiplied colour and alpha as parameters, and the [H,W] images they
    make (zero outside `box`, as a layer's footprint)."""
    g = torch.Generator().manual_seed(seed)
    y0, y1, x0, x1 = box
    cb = (torch.rand(y1 - y0, x1 - x0, 3, generator=g, dtype=dtype) * 0.5).requires_grad_()
    ab = (torch.rand(y1 - y0, x1 - x0, 1, generator=g, dtype=dtype) * 0.9 + 0.05).requires_grad_()
    pad = (0, 0, x0, W - x1, y0, H - y1)
    return cb, ab, torch.nn.functional.pad(cb, pad), torch.nn.functional.pad(ab, pad)


@pytest.mark.parametrize("box", [(12, 25, 20, 31), (0, 9, 0, 14), (30, 40, 47, 56), (0, 40, 0, 56),
                                 (19, 20, 27, 28)])
@pytest.mark.parametrize("lam", [0.2, 0.0])
def test_gradient_equals_the_full_images_in_float64(box, lam):
    g = torch.Generator().manual_seed(1)
    static = torch.rand(H, W, 3, generator=g, dtype=torch.float64)
    gt = torch.rand(H, W, 3, generator=g, dtype=torch.float64)
    ones = torch.ones(H, W, dtype=torch.float64)
    grads, values = [], []
    for crop in (False, True):
        cb, ab, c, a = _layer(box)
        pred = composite(c, a, static)
        if crop:
            assert footprint_box(a) == box
            loss = photometric_loss_in_box(pred, gt, footprint_box(a), lam)
        else:
            loss, _ = photometric_loss(pred, gt, ones, lam)
        loss.backward()
        grads.append((cb.grad, ab.grad))
        values.append(float(loss.detach()))
    for full, cropped in zip(grads[0], grads[1]):
        assert torch.allclose(full, cropped, rtol=0, atol=1e-15), float((full - cropped).abs().max())
    assert abs(grads[0][1]).sum() > 0
    # the value differs by a constant: what lies outside the box, the same for another layer
    _, _, c, a = _layer(box, seed=5)
    pred = composite(c, a, static)
    full2 = float(photometric_loss(pred, gt, ones, lam)[0].detach())
    box2 = float(photometric_loss_in_box(pred, gt, box, lam).detach())
    assert abs((values[0] - values[1]) - (full2 - box2)) < 1e-12


def test_nothing_covered_gives_a_zero_loss_with_a_gradient_path():
    a = torch.zeros(H, W, 1, requires_grad=True)
    assert footprint_box(a) is None
    pred = composite(torch.zeros(H, W, 3), a, torch.rand(H, W, 3))
    loss = photometric_loss_in_box(pred, torch.rand(H, W, 3), None)
    loss.backward()
    assert float(loss.detach()) == 0.0 and float(a.grad.abs().sum()) == 0.0


def test_parameter_gradients_of_a_rasterized_layer_match_the_full_loss():
    """Through the rasterizer: a pixel where the layer's alpha is 0 gives no Gaussian any
    gradient, so the crop loses nothing."""
    torch.manual_seed(0)
    K = torch.tensor([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]])
    xyz = torch.tensor([[0.1, 0.05, 3.0], [-0.2, 0.0, 3.5], [0.05, -0.1, 2.8]])
    static = torch.rand(H, W, 3)
    gt = torch.rand(H, W, 3)
    grads = []
    for crop in (False, True):
        m = Gaussians4D.from_points(xyz, torch.zeros(3), torch.tensor([[0.8, 0.2, 0.1]]).expand(3, 3),
                                    0.05, 0.5, opacity=0.8)
        m.requires_grad_(True)
        r = render_dynamic(m, 0.0, torch.eye(4), K, W, H, backend="cpu")
        pred = composite(r["color"], r["alpha"], static)
        box = footprint_box(r["alpha"])
        assert box is not None and (box[1] - box[0]) * (box[3] - box[2]) < H * W / 2
        loss = (photometric_loss_in_box(pred, gt, box) if crop else
                photometric_loss(pred, gt, torch.ones(H, W))[0])
        loss.backward()
        grads.append({k: p.grad.clone() for k, p in m.params.items() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and grads[0]
    for k in grads[0]:
        assert torch.allclose(grads[0][k], grads[1][k], rtol=1e-4, atol=1e-7), k
