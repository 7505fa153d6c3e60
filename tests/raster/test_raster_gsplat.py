"""cpu backend vs gsplat (CUDA). Skips where CUDA or gsplat is absent.

Scene kept inside the rules both share: opacities < 0.99 (gsplat clamps alpha at 0.999,
we at 0.99, as 3DGS) and Gaussians whose boxes stay inside the image (gsplat clips radii
to the image size)."""
from __future__ import annotations

import os

import pytest
import torch

from dshgs.raster import rasterize

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (no GPU here)")


@cuda
def test_cpu_matches_gsplat():
    pytest.importorskip("gsplat", reason="gsplat not installed (pip install -e '.[gpu]')")
    g = torch.Generator().manual_seed(int(os.environ.get("DSHGS_RASTER_SEED", "20261216")) % 100000)
    N, W, H = 300, 64, 48
    means = torch.randn(N, 3, generator=g) * 0.4 + torch.tensor([0, 0, 3.0])
    quats = torch.randn(N, 4, generator=g)
    scales = torch.exp(torch.randn(N, 3, generator=g) * 0.3 - 3.0)
    opac = torch.sigmoid(torch.randn(N, generator=g)).clamp(max=0.95)
    sh = torch.randn(N, 16, 3, generator=g) * 0.2
    vm = torch.eye(4)[None]
    K = torch.tensor([[[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]]])
    res = {}
    for dev, backend in (("cpu", "cpu"), ("cuda", "gsplat")):
        leaves = [t.to(dev).requires_grad_() for t in (means, quats, scales, opac, sh)]
        out, alpha, meta = rasterize(*leaves, vm.to(dev), K.to(dev), W, H, sh_degree=3,
                                     backend=backend, render_mode="RGB+ED")
        (out[..., :3].square().sum() + alpha.sum()).backward()
        res[backend] = [out.detach().cpu(), alpha.detach().cpu()] + [x.grad.cpu() for x in leaves]
    names = ["image", "alpha", "means", "quats", "scales", "opacities", "sh"]
    for n, a, b in zip(names, res["cpu"], res["gsplat"]):
        err = ((a - b).norm() / b.norm().clamp_min(1e-12)).item()
        assert err < (1e-4 if n in ("image", "alpha") else 2e-3), f"{n}: rel err {err}"
