"""Significance (gaussians/significance.py): each Gaussian's blending weight summed over
pixels, against the weights composited by hand, and the share-based selection."""
import math

import torch

from dshgs.gaussians.significance import blend_weights, least_significant


def _two_gaussians():
    # two isotropic Gaussians on the optical axis, the nearer one in front (z 2 < 3)
    means = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0]])
    quats = torch.tensor([[1.0, 0, 0, 0], [1.0, 0, 0, 0]])
    scales = torch.full((2, 3), 0.15)
    opac = torch.tensor([0.6, 0.9])
    K = torch.tensor([[[40.0, 0, 16.0], [0, 40.0, 16.0], [0, 0, 1]]])
    return means, quats, scales, opac, torch.eye(4)[None], K


def test_blend_weights_equal_the_composited_weights_summed_over_pixels():
    """sum_p w_i(p) from the colour gradient against the weights composited by hand from the
    rasterizer's own alphas: w_front = a_f, w_back = a_b (1 - a_f) per pixel."""
    from dshgs.raster import rasterize

    means, quats, scales, opac, V, K = _two_gaussians()
    w = blend_weights(means, quats, scales, opac, V, K, 32, 32)
    alphas = []
    for i in range(2):  # each Gaussian alone: its own alpha per pixel
        _, a, _ = rasterize(means[i:i + 1], quats[i:i + 1], scales[i:i + 1], opac[i:i + 1],
                            torch.ones(1, 3), V, K, 32, 32)
        alphas.append(a[0, ..., 0].double())
    want = torch.stack([alphas[0].sum(), (alphas[1] * (1 - alphas[0])).sum()])
    torch.testing.assert_close(w, want, rtol=1e-4, atol=1e-4)
    assert w[0] > 0 and w[1] > 0
    # per-pixel weights: the left half of the image only
    half = torch.zeros(32, 32)
    half[:, :16] = 1
    wl = blend_weights(means, quats, scales, opac, V, K, 32, 32, [half])
    want_l = torch.stack([alphas[0][:, :16].sum(), (alphas[1] * (1 - alphas[0]))[:, :16].sum()])
    torch.testing.assert_close(wl, want_l, rtol=1e-4, atol=1e-4)


def test_least_significant_takes_the_smallest_whose_sum_stays_within_the_share():
    w = torch.tensor([5.0, 0.1, 3.0, 0.4, 1.5], dtype=torch.float64)  # total 10
    assert least_significant(w, 0.0).sum() == 0
    assert least_significant(w, 0.01).tolist() == [False, True, False, False, False]   # 0.1 <= 0.1
    assert least_significant(w, 0.05).tolist() == [False, True, False, True, False]    # 0.5 <= 0.5
    assert least_significant(w, 0.19).tolist() == [False, True, False, True, False]    # +1.5 -> 2.0 > 1.9
    assert least_significant(w, 0.2).tolist() == [False, True, False, True, True]
    assert least_significant(torch.zeros(3, dtype=torch.float64), 0.5).sum() == 0   # nothing to weigh
    assert not math.isnan(float(least_significant(w, 0.5).sum()))
