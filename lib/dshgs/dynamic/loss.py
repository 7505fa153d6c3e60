"""Stage 06's photometric loss on the dynamic layer's footprint.

In the alpha composite (Eq. 7) the frame is the frozen static render wherever the dynamic
layer covers no pixel, so the loss there is a constant with no gradient. Computing it only
on the layer's bounding box, grown by what SSIM's windows reach, gives the full frame's
gradient exactly at a fraction of the pixels (the loss was about half of a 06 step at
480x270; a mover's box is typically a quarter to three quarters of the frame).
"""
from __future__ import annotations

import torch
from torch import Tensor

from ..train.losses import SSIM_RADIUS, masked_ssim_map


def footprint_box(alpha: Tensor) -> tuple[int, int, int, int] | None:
    """(y0, y1, x0, x1), the bounding box of the pixels a layer covers (alpha [H,W] or
    [H,W,1] > 0), or None when it covers none. The rasterizer skips a Gaussian wherever
    its alpha is under 1/255, so outside this box the layer has no pixel and no gradient."""
    cov = (alpha[..., 0] if alpha.dim() == 3 else alpha).detach() > 0
    rows, cols = cov.any(1), cov.any(0)
    if not bool(rows.any()):
        return None
    ys, xs = torch.nonzero(rows).flatten(), torch.nonzero(cols).flatten()
    return int(ys[0]), int(ys[-1]) + 1, int(xs[0]), int(xs[-1]) + 1


def photometric_loss_in_box(pred: Tensor, gt: Tensor, box: tuple[int, int, int, int] | None,
                            ssim_lambda: float = 0.2) -> Tensor:
    """The unmasked `photometric_loss` (every pixel weighted 1) computed on a crop, for a
    render that is a fixed image outside `box` (stage 06: a dynamic layer over the frozen
    static render). Its gradient in `pred` is the full image's, exactly; its value differs
    from the full loss by a constant (what lies outside the box).

    Why exact: an L1 term outside the box has no gradient, and SSIM at a pixel depends on
    the pixels within SSIM_RADIUS of it. So SSIM is computed on the box grown by
    2 SSIM_RADIUS, and summed over the box grown by SSIM_RADIUS, whose windows lie wholly in
    that crop (or where the image ends, as on the full image); both sums are divided by the
    full image's pixel count. The cost follows the box, not the frame: a mover covering a
    fifth of the frame pays about a fifth of the loss."""
    H, W = pred.shape[:2]
    if box is None:
        return pred.sum() * 0.0
    y0, y1, x0, x1 = box
    r = SSIM_RADIUS

    def grow(k: int):
        return max(y0 - k, 0), min(y1 + k, H), max(x0 - k, 0), min(x1 + k, W)

    cy0, cy1, cx0, cx1 = grow(2 * r)
    sy0, sy1, sx0, sx1 = grow(r)
    p, g = pred[cy0:cy1, cx0:cx1], gt[cy0:cy1, cx0:cx1]
    n = float(H * W)
    l1 = (p - g).abs().mean(-1).sum() / n
    if ssim_lambda <= 0:
        return l1
    ones = torch.ones(p.shape[:2], dtype=p.dtype, device=p.device)
    smap, _ = masked_ssim_map(p, g, ones)
    inner = smap[0, sy0 - cy0:sy1 - cy0, sx0 - cx0:sx1 - cx0].sum() / n
    return (1.0 - ssim_lambda) * l1 - ssim_lambda * inner
