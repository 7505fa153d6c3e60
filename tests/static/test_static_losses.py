"""Masked L1 / D-SSIM (stage 05): against float64 references, and masked pixels are inert."""
import numpy as np
import torch

from dshgs.eval.metrics import ssim_map as ssim_map_ref
from dshgs.train.losses import masked_dssim, masked_l1, masked_ssim_map, photometric_loss


def _pair(seed, h=32, w=40):
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(h, w, 3, generator=g, dtype=torch.float64)
    pred = (gt + 0.1 * torch.randn(h, w, 3, generator=g, dtype=torch.float64)).clamp(0, 1)
    return pred, gt


def test_full_mask_ssim_matches_reference_on_interior():
    pred, gt = _pair(0)
    smap, valid = masked_ssim_map(pred, gt, torch.ones(32, 40, dtype=torch.float64))
    ref = ssim_map_ref(pred.numpy(), gt.numpy())  # [H-10, W-10], whole windows only
    ours = smap[0, 5:-5, 5:-5].numpy()
    assert np.abs(ours - ref).max() < 1e-10
    assert bool((valid == 1).all())


def test_full_mask_l1_is_plain_mean():
    pred, gt = _pair(1)
    l1 = masked_l1(pred, gt, torch.ones(32, 40, dtype=torch.float64))
    assert abs(float(l1) - float((pred - gt).abs().mean())) < 1e-12


def test_masked_pixels_neither_help_nor_hurt():
    pred, gt = _pair(2)
    m = torch.ones(32, 40, dtype=torch.float64)
    m[8:20, 10:25] = 0.0
    g = torch.Generator().manual_seed(3)
    # Change the ground truth and the prediction arbitrarily inside the mask.
    gt2, pred2 = gt.clone(), pred.clone()
    gt2[8:20, 10:25] = torch.rand(12, 15, 3, generator=g, dtype=torch.float64)
    pred2[8:20, 10:25] = torch.rand(12, 15, 3, generator=g, dtype=torch.float64)
    for lam in (0.0, 0.2, 1.0):
        a, _ = photometric_loss(pred, gt, m, lam)
        b, _ = photometric_loss(pred2, gt2, m, lam)
        assert abs(float(a) - float(b)) < 1e-12
    p = pred.clone().requires_grad_(True)
    loss, _ = photometric_loss(p, gt, m, 0.2)
    loss.backward()
    assert float(p.grad[8:20, 10:25].abs().max()) == 0.0
    assert float(p.grad[m > 0].abs().sum()) > 0.0


def test_masked_ssim_equals_ssim_of_static_window_pixels():
    # At one pixel, the masked SSIM is SSIM with means/variances over the static pixels
    # of its window, weighted by the Gaussian taps: check against a direct float64 sum.
    pred, gt = _pair(4)
    m = torch.ones(32, 40, dtype=torch.float64)
    m[:, 22:] = 0.0
    smap, valid = masked_ssim_map(pred, gt, m)
    r, s = 5, 1.5
    x = np.arange(-r, r + 1)
    w1 = np.exp(-x * x / (2 * s * s)); w1 /= w1.sum()
    W2 = np.outer(w1, w1)
    i, j = 16, 19   # static, its window reaches into the masked columns
    win = (slice(i - r, i + r + 1), slice(j - r, j + r + 1))
    wm = W2 * m.numpy()[win]
    vals = []
    for c in range(3):
        a, b = pred.numpy()[win][..., c], gt.numpy()[win][..., c]
        n = wm.sum()
        ma, mb = (wm * a).sum() / n, (wm * b).sum() / n
        va = (wm * a * a).sum() / n - ma ** 2
        vb = (wm * b * b).sum() / n - mb ** 2
        cab = (wm * a * b).sum() / n - ma * mb
        vals.append((2 * ma * mb + 1e-4) * (2 * cab + 9e-4) / ((ma ** 2 + mb ** 2 + 1e-4) * (va + vb + 9e-4)))
    assert abs(float(smap[0, i, j]) - np.mean(vals)) < 1e-10
    assert float(valid[0, i, 25]) == 0.0 and float(valid[0, i, j]) == 1.0


def test_dssim_zero_for_identical_and_empty_mask_is_safe():
    _, gt = _pair(5)
    m = torch.ones(32, 40, dtype=torch.float64)
    assert abs(float(masked_dssim(gt, gt, m))) < 1e-12
    z = torch.zeros_like(m)
    p = gt.clone().requires_grad_(True)
    loss, _ = photometric_loss(p, gt * 0.5, z, 0.2)
    loss.backward()
    assert torch.isfinite(loss) and float(p.grad.abs().max()) == 0.0
