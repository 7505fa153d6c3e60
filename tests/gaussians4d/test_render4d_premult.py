"""premultiplied: what an 8-bit RGBA layer can hold, so render == Eq. 7 of the written layers."""
import numpy as np
import torch

from dshgs.dynamic.outputs import foreground_rgba
from dshgs.gaussians4d.render import composite, premultiplied


def test_over_bright_splat_is_clamped_to_its_alpha_and_the_layers_recompose_the_render():
    # a premultiplied colour of 0.9 under alpha 0.5 is a straight colour of 1.8: no PNG holds it
    c = torch.tensor([[[0.9, 0.2, -0.1]]])
    a = torch.tensor([[[0.5]]])
    bg = torch.tensor([[[0.3, 0.6, 0.1]]])
    cc, aa = premultiplied(c, a)
    assert torch.equal(cc, torch.tensor([[[0.5, 0.2, 0.0]]])) and torch.equal(aa, a)
    img = composite(cc, aa, bg)
    fg = foreground_rgba(cc, aa).astype(np.float64) / 255
    rec = fg[..., :3] * fg[..., 3:] + (1 - fg[..., 3:]) * bg.numpy()
    assert np.abs(rec - img.numpy()).max() < 2 / 255
    # and without the clamp the layers could not give it back
    fg_raw = foreground_rgba(c.clamp_min(0), a).astype(np.float64) / 255
    raw = fg_raw[..., :3] * fg_raw[..., 3:] + (1 - fg_raw[..., 3:]) * bg.numpy()
    assert np.abs(raw - composite(c.clamp_min(0), a, bg).numpy()).max() > 0.3


def test_alpha_is_clamped_to_the_unit_interval():
    c, a = premultiplied(torch.full((1, 1, 3), 2.0), torch.full((1, 1, 1), 1.4))
    assert float(a) == 1.0 and torch.equal(c, torch.ones(1, 1, 3))
