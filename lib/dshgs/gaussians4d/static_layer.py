"""The frozen static layer: 3D Gaussians from stage 05 (plus demoted 4D ones), no gradients.

Held activated for rendering: means [N,3], covars [N,3,3], opacities [N] in [0,1],
sh [N,K,3] of degree `sh_degree`; and raw (log scales, wxyz quats, opacity logits) for
writing it back as a 3DGS PLY.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..errors import DshgsError
from ..gaussians.sh import degree_from_bases, num_sh_bases
from ..raster.projection import covariance_from_quat_scale
from . import ply3d


@dataclass
class StaticLayer:
    means: Tensor           # [N,3]
    log_scales: Tensor      # [N,3]
    quats: Tensor           # [N,4] wxyz
    opacity_logits: Tensor  # [N]
    sh: Tensor              # [N,K,3]

    @property
    def sh_degree(self) -> int:
        return degree_from_bases(self.sh.shape[1])

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def opacities(self) -> Tensor:
        return torch.sigmoid(self.opacity_logits)

    @property
    def covars(self) -> Tensor:
        return covariance_from_quat_scale(self.quats, torch.exp(self.log_scales))

    @classmethod
    def empty(cls, sh_degree: int = 0) -> "StaticLayer":
        k = num_sh_bases(sh_degree)
        return cls(torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0),
                   torch.zeros(0, k, 3))

    @classmethod
    def from_arrays(cls, d: dict) -> "StaticLayer":
        t = {k: torch.as_tensor(np.asarray(d[k]), dtype=torch.float32)
             for k in ("means", "log_scales", "quats", "opacity_logits", "sh")}
        return cls(t["means"], t["log_scales"], t["quats"], t["opacity_logits"].reshape(-1), t["sh"])

    @classmethod
    def from_ply(cls, path: Path) -> "StaticLayer":
        return cls.from_arrays(ply3d.read_ply(path))

    def write_ply(self, path: Path) -> None:
        ply3d.write_ply(path, self.means.numpy(), self.log_scales.numpy(), self.quats.numpy(),
                        self.opacity_logits.numpy(), self.sh.numpy())

    def with_sh_bases(self, k: int) -> Tensor:
        """sh padded with zeros (or truncated) to k coefficients [N,k,3]."""
        have = self.sh.shape[1]
        if have >= k:
            return self.sh[:, :k]
        return torch.cat([self.sh, self.sh.new_zeros(len(self), k - have, 3)], 1)

    def cat(self, other: "StaticLayer") -> "StaticLayer":
        k = max(self.sh.shape[1], other.sh.shape[1])
        return StaticLayer(torch.cat([self.means, other.means]),
                           torch.cat([self.log_scales, other.log_scales]),
                           torch.cat([self.quats, other.quats]),
                           torch.cat([self.opacity_logits, other.opacity_logits]),
                           torch.cat([self.with_sh_bases(k), other.with_sh_bases(k)]))

    def to(self, device) -> "StaticLayer":
        return StaticLayer(*(x.to(device) for x in (self.means, self.log_scales, self.quats,
                                                    self.opacity_logits, self.sh)))


def load_static(folder: Path) -> StaticLayer:
    """The static model of a 05_static artifact: static.ply (3DGS PLY)."""
    ply = Path(folder) / "static.ply"
    if not ply.is_file():
        raise DshgsError(f"{ply}: missing; stage 06 needs 05_static's static.ply, re-run 05_static")
    layer = StaticLayer.from_ply(ply)
    if not torch.isfinite(layer.means).all():
        raise DshgsError(f"{ply}: non-finite Gaussian positions; re-run 05_static")
    return layer
