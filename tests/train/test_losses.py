"""Masked L1 / D-SSIM (train/losses.py, 05 and 06): against float64 references, and masked
pixels are inert."""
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


def _ssim_map_by_autograd(pred, gt, m):
    """The masked SSIM map written op by op (autograd differentiates it): the reference
    for the closed-form backward."""
    import torch.nn.functional as F
    r, s = 5, 1.5
    t = torch.arange(-r, r + 1, dtype=torch.float64)
    w = torch.exp(-t * t / (2 * s * s))
    w = (w / w.sum()).to(pred.dtype)
    def blur(v):
        c = v.shape[1]
        v = F.conv2d(v, w.view(1, 1, 1, -1).expand(c, 1, 1, -1), padding=(0, r), groups=c)
        return F.conv2d(v, w.view(1, 1, -1, 1).expand(c, 1, -1, 1), padding=(r, 0), groups=c)
    x, y, mm = pred.permute(2, 0, 1)[None], gt.permute(2, 0, 1)[None], m[None, None]
    n = blur(mm).clamp_min(1e-6)
    mx, my = blur(mm * x) / n, blur(mm * y) / n
    vx, vy = blur(mm * x * x) / n - mx ** 2, blur(mm * y * y) / n - my ** 2
    cxy = blur(mm * x * y) / n - mx * my
    ssim = ((2 * mx * my + 1e-4) * (2 * cxy + 9e-4)) / ((mx ** 2 + my ** 2 + 1e-4) * (vx + vy + 9e-4))
    return ssim.mean(1)


def test_closed_form_ssim_gradient_equals_autograd_in_float64():
    # The map's backward is written by hand (losses._MaskedSSIM): it must be the exact
    # derivative, masked and unmasked, for any upstream gradient.
    pred, gt = _pair(7)
    m = torch.ones(32, 40, dtype=torch.float64)
    m[5:17, 9:30] = 0.0
    m[20:, :6] = 0.5
    g = torch.Generator().manual_seed(8)
    upstream = torch.rand(1, 32, 40, generator=g, dtype=torch.float64)
    for weight in (torch.ones_like(m), m):
        p1 = pred.clone().requires_grad_(True)
        smap, _ = masked_ssim_map(p1, gt, weight)
        (smap * upstream).sum().backward()
        p2 = pred.clone().requires_grad_(True)
        ref = _ssim_map_by_autograd(p2, gt, weight)
        (ref * upstream).sum().backward()
        assert float((smap - ref).detach().abs().max()) < 1e-12
        assert float((p1.grad - p2.grad).abs().max()) < 1e-12 * float(p2.grad.abs().max()) + 1e-14
        assert float(p2.grad.abs().max()) > 1e-3  # the comparison is not between zeros


def test_closed_form_ssim_gradient_passes_gradcheck():
    pred, gt = _pair(9, h=14, w=15)
    m = torch.ones(14, 15, dtype=torch.float64)
    m[3:8, 4:9] = 0.0
    p = pred.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: masked_ssim_map(v, gt, m)[0], (p,), eps=1e-6, atol=1e-8)


def test_compiled_blur_is_the_zero_padded_gaussian_window():
    # losses._blur runs the compiled kernel on the CPU (raster/kernel/blur.h). The blur of a
    # unit impulse is the window's outer product, cut (not renormalised) at the border:
    # zero padding, as the conv2d path and the normalised-convolution SSIM assume.
    from dshgs.raster import cpu_ext
    from dshgs.train import losses

    if cpu_ext.load() is None:
        import pytest

        pytest.skip(f"compiled CPU kernel unavailable: {cpu_ext.failure_reason()}")
    w = losses._window(torch.float64, torch.device("cpu"))
    r = losses.SSIM_RADIUS
    for y0, x0 in [(12, 17), (0, 0), (2, 38), (31, 1)]:
        x = torch.zeros(1, 2, 32, 40, dtype=torch.float64)
        x[0, 1, y0, x0] = 1.0
        out = losses._blur(x)
        ref = torch.zeros(32, 40, dtype=torch.float64)
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                if 0 <= y0 + dy < 32 and 0 <= x0 + dx < 40:
                    ref[y0 + dy, x0 + dx] = w[dy + r] * w[dx + r]
        assert float((out[0, 1] - ref).abs().max()) < 1e-16
        assert float(out[0, 0].abs().max()) == 0.0
    # random planes: the kernel, the conv2d path, float32 against float64
    g = torch.Generator().manual_seed(3)
    for shape in [(2, 5, 27, 48), (1, 1, 3, 4), (1, 3, 1, 1)]:
        x = torch.rand(*shape, generator=g, dtype=torch.float64)
        ref = losses._blur_conv(x)
        assert float((losses._blur(x) - ref).abs().max()) < 1e-14
        assert float((losses._blur(x.float()).double() - ref).abs().max()) < 1e-6
