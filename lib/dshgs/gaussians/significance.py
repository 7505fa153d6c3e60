"""Significance pruning: how much of the images each Gaussian makes, and dropping the ones
that make least (LightGaussian's global significance, Fan et al., NeurIPS 2024; Taming
3DGS's scores, Mallick et al., SIGGRAPH Asia 2024).

A pixel is sum_i w_i c_i + T bg with blending weights w_i = alpha_i prod_{j<i} (1 - alpha_j).
A Gaussian's significance is the sum of its w_i over every pixel of every training view
(optionally weighted per pixel: only static pixels count in stage 05). It is computed
exactly with the rasterizer itself: rendering constant colour 1 and back-propagating the
(weighted) sum of the image gives d(sum)/d(c_i) = sum_p weight(p) w_i(p), one forward and
backward per view, no kernel of its own.

Dropping the Gaussians of least significance whose weights add up to a share s of the
total removes at most s of the light the model puts on the images (before the rest
re-adapt: the Gaussians behind a pruned one see a little more transmittance). Gradient
densification leaves many such Gaussians: on the 40-frame synth `still` at 120k, 29 % of
them carry 1 % of the weight, 51 % carry 5 % (bench/results/static.md).
"""
from __future__ import annotations

import torch
from torch import Tensor


def blend_weights(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor,
                  viewmats: Tensor, Ks: Tensor, width: int, height: int,
                  pixel_weights: list[Tensor] | None = None) -> Tensor:
    """[N] float64: sum over the views (viewmats [V,4,4], Ks [V,3,3]) and their pixels of
    each Gaussian's blending weight; `pixel_weights[v]` [H,W] weighs view v's pixels (None:
    all 1)."""
    from ..raster import rasterize

    n = means.shape[0]
    total = torch.zeros(n, dtype=torch.float64)
    args = [t.detach() for t in (means, quats, scales, opacities)]
    for v in range(viewmats.shape[0]):
        def render(ones: Tensor) -> Tensor:
            return rasterize(*args, ones, viewmats[v:v + 1], Ks[v:v + 1], width, height)[0][0, ..., 0]
        total += render_weights(render, n, means.device, None if pixel_weights is None else pixel_weights[v])
    return total


def render_weights(render, m: int, device, pixel_weight: Tensor | None = None) -> Tensor:
    """[m] float64 (CPU): sum over pixels of each of the m Gaussians' blending weight in one
    render. render(colors [m,1]) -> image [H,W] of those constant colours (any layer: the 3D
    model, or 4D Gaussians sliced at a time); pixel_weight [H,W] or None."""
    ones = torch.ones(m, 1, device=device, requires_grad=True)
    img = render(ones)
    if pixel_weight is not None:
        img = img * pixel_weight.to(img.dtype).to(img.device)
    img.sum().backward()
    return ones.grad[:, 0].double().cpu()


def least_significant(weights: Tensor, share: float) -> Tensor:
    """bool [N]: the Gaussians of least weight whose weights add up to at most `share` of
    the total (none for share <= 0)."""
    n = weights.shape[0]
    out = torch.zeros(n, dtype=torch.bool)
    tot = float(weights.sum())
    if share <= 0 or n == 0 or tot <= 0:
        return out
    order = torch.argsort(weights)
    cum = torch.cumsum(weights[order], 0) / tot
    out[order[cum <= share]] = True
    return out
