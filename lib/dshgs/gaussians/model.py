"""3D Gaussian model: raw parameters, activations, init from a point cloud, optimisers.

Parameters (a torch.nn.ParameterDict, names as in gsplat's simple_trainer, so the
strategy in `strategy.py` can edit them in place):
    means [N,3] world units; quats [N,4] (w,x,y,z), unnormalised; scales [N,3] log of
    the standard deviations; opacities [N] logits; sh0 [N,1,3] SH DC; shN [N,K-1,3]
    higher SH bands, K = (sh_degree+1)^2.
Activations: exp(scales), sigmoid(opacities), quats normalised by the rasteriser.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..errors import DshgsError
from ..raster.sh import num_sh_bases, rgb_to_sh

# 3DGS learning rates (Kerbl et al. 2023, arguments/__init__.py)
LR_MEANS_INIT = 1.6e-4
LR_MEANS_FINAL = 1.6e-6
LR = {"sh0": 2.5e-3, "shN": 2.5e-3 / 20.0, "opacities": 0.05, "scales": 5e-3, "quats": 1e-3}


def knn_mean_distance(points: Tensor, k: int = 3) -> Tensor:
    """sqrt of the mean squared distance to the k nearest other points, [N] (as 3DGS's
    distCUDA2 and gsplat's init), in float64, returned in the points' dtype.

    A k-d tree (scipy's cKDTree): O(N log N) time and O(N) memory, where the exact
    all-pairs form needed a 2048 x N block per chunk (~2.5 GB at 150k points). The query
    asks for k+1 neighbours and drops the nearest, which is the point itself at distance
    0; with duplicates several neighbours sit at 0 and dropping any one of them leaves the
    same distances, so the result equals the all-pairs one (tests/gaussians/test_knn.py)."""
    from scipy.spatial import cKDTree

    n = points.shape[0]
    if n <= 1:
        return torch.ones(n, dtype=points.dtype, device=points.device)
    k = min(k, n - 1)
    p = points.detach().double().cpu().numpy()
    if not np.isfinite(p).all():
        raise DshgsError("knn_mean_distance: the points hold NaN or inf; drop them first")
    d, _ = cKDTree(p).query(p, k=k + 1, workers=max(1, torch.get_num_threads()))
    d2 = np.square(d[:, 1:]).mean(1)
    out = torch.from_numpy(np.sqrt(np.maximum(d2, 1e-7)))
    return out.to(dtype=points.dtype, device=points.device)


COLOR_MARGIN = 1.0 / 255  # initial colours stay this far inside (0, 1) (from_points)

class GaussianModel(torch.nn.Module):
    """A set of 3D Gaussians with SH colours up to `max_sh_degree`."""

    def __init__(self, params: dict[str, Tensor], max_sh_degree: int = 3):
        super().__init__()
        self.max_sh_degree = int(max_sh_degree)
        self.params = torch.nn.ParameterDict(
            {k: torch.nn.Parameter(v.detach().clone()) for k, v in params.items()})
        self._check()

    def _check(self) -> None:
        n = self.params["means"].shape[0]
        want = {"means": (n, 3), "quats": (n, 4), "scales": (n, 3), "opacities": (n,),
                "sh0": (n, 1, 3), "shN": (n, num_sh_bases(self.max_sh_degree) - 1, 3)}
        for k, shape in want.items():
            if k not in self.params or tuple(self.params[k].shape) != shape:
                got = tuple(self.params[k].shape) if k in self.params else None
                raise DshgsError(f"Gaussian parameter {k!r} must be {shape}, got {got}")

    # -- construction ---------------------------------------------------------------
    @classmethod
    def from_points(cls, points: Tensor, colors: Tensor | None = None, sh_degree: int = 3,
                    init_opacity: float = 0.1, init_scale: float = 1.0) -> "GaussianModel":
        """points [N,3] world; colors [N,3] in [0,1] (or uint8 0..255; kept COLOR_MARGIN off 0 and
        1), default grey.
        Scales from the nearest-neighbour distances, identity rotations, opacity 0.1."""
        points = torch.as_tensor(points, dtype=torch.float32)
        n = points.shape[0]
        if colors is None:
            colors = torch.full((n, 3), 0.5)
        colors = torch.as_tensor(colors)
        colors = colors.float() / 255.0 if colors.dtype == torch.uint8 else colors.float()
        # a colour at 0 sits on the renderer's clamp max(SH + 0.5, 0), where its gradient is 0
        # (float rounding puts it just under): a black start would stay black for good
        colors = colors.clamp(COLOR_MARGIN, 1 - COLOR_MARGIN)
        dist = knn_mean_distance(points)
        K = num_sh_bases(sh_degree)
        params = {
            "means": points.clone(),
            "quats": torch.tensor([1.0, 0.0, 0.0, 0.0]).repeat(n, 1),
            "scales": torch.log(dist * init_scale)[:, None].repeat(1, 3),
            "opacities": torch.full((n,), math.log(init_opacity / (1 - init_opacity))),
            "sh0": rgb_to_sh(colors)[:, None, :],
            "shN": torch.zeros(n, K - 1, 3),
        }
        return cls(params, sh_degree)

    # -- activated views ------------------------------------------------------------
    def __len__(self) -> int:
        return self.params["means"].shape[0]

    @property
    def means(self) -> Tensor:
        return self.params["means"]

    @property
    def quats(self) -> Tensor:
        q = self.params["quats"]
        return q * torch.rsqrt((q * q).sum(-1, keepdim=True).clamp_min(1e-24))

    @property
    def scales(self) -> Tensor:
        return torch.exp(self.params["scales"])

    @property
    def opacities(self) -> Tensor:
        return torch.sigmoid(self.params["opacities"])

    @property
    def sh(self) -> Tensor:
        """[N,K,3] all SH coefficients."""
        return torch.cat([self.params["sh0"], self.params["shN"]], 1)

    def render(self, viewmats: Tensor, Ks: Tensor, width: int, height: int,
               sh_degree: int | None = None, **kwargs: Any):
        """`dshgs.raster.rasterize` with this model's activated parameters."""
        from ..raster import rasterize

        deg = self.max_sh_degree if sh_degree is None else min(sh_degree, self.max_sh_degree)
        return rasterize(self.means, self.params["quats"], self.scales, self.opacities,
                         self.sh, viewmats, Ks, width, height, sh_degree=deg, **kwargs)

    # -- optimisation ---------------------------------------------------------------
    def make_optimizers(self, scene_extent: float, batch_size: int = 1
                        ) -> dict[str, torch.optim.Optimizer]:
        """One Adam per parameter (as gsplat, so the strategy can edit each), 3DGS rates;
        means' rate is 1.6e-4 * extent (see `means_lr`). eps 1e-15 as 3DGS. Fused: one
        kernel per step instead of a dozen elementwise passes (100k Gaussians on 2 CPU
        threads: 5.9 ms a step against 21.6 ms for the default)."""
        lrs = dict(LR, means=LR_MEANS_INIT * scene_extent)
        scale = math.sqrt(batch_size)
        return {k: torch.optim.Adam([{"params": [p], "lr": lrs[k] * scale, "name": k}], fused=True,
                                    eps=1e-15 / scale, betas=(1 - batch_size * 0.1, 1 - batch_size * 0.001))
                for k, p in self.params.items()}

    @staticmethod
    def means_lr(step: int, max_steps: int, scene_extent: float) -> float:
        """3DGS position schedule: log-linear from 1.6e-4 to 1.6e-6 (times the extent)."""
        t = min(max(step / max(max_steps, 1), 0.0), 1.0)
        return scene_extent * math.exp((1 - t) * math.log(LR_MEANS_INIT) + t * math.log(LR_MEANS_FINAL))

    @staticmethod
    def set_means_lr(optimizers: dict[str, torch.optim.Optimizer], lr: float) -> None:
        for g in optimizers["means"].param_groups:
            g["lr"] = lr

    @staticmethod
    def sh_degree_at(step: int, max_degree: int, every: int = 1000) -> int:
        """SH degree in use at `step`: raised by one every `every` steps (3DGS)."""
        return min(max_degree, step // every)

    # -- checkpoints ----------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """Plain state dict (tensors, ints): loadable with torch.load(weights_only=True)."""
        return {"params": {k: v.detach().cpu() for k, v in self.params.items()},
                "max_sh_degree": self.max_sh_degree}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> "GaussianModel":
        return cls(state["params"], state["max_sh_degree"])


def save_checkpoint(path: str | Path, model: GaussianModel,
                    optimizers: dict[str, torch.optim.Optimizer] | None = None,
                    strategy_state: dict[str, Any] | None = None, step: int = 0) -> Path:
    """Write model (+ optimiser and strategy state) to `path` (torch.save of plain dicts)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"model": model.state(), "step": int(step),
            "optimizers": {k: o.state_dict() for k, o in (optimizers or {}).items()},
            "strategy": {k: (v.detach().cpu() if isinstance(v, Tensor) else v)
                         for k, v in (strategy_state or {}).items()}}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path, scene_extent: float | None = None):
    """-> (model, optimizers or None, strategy_state, step). Uses weights_only=True.
    Optimisers are rebuilt (and their state restored) when `scene_extent` is given."""
    path = Path(path)
    if not path.exists():
        raise DshgsError(f"{path}: no such checkpoint; train first or fix the path")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    model = GaussianModel.from_state(blob["model"])
    optimizers = None
    if scene_extent is not None:
        optimizers = model.make_optimizers(scene_extent)
        for k, sd in blob.get("optimizers", {}).items():
            if k in optimizers:
                optimizers[k].load_state_dict(sd)
    return model, optimizers, blob.get("strategy", {}), int(blob.get("step", 0))
