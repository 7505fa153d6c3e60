"""The frozen static layer: 3D Gaussians from stage 05 (plus demoted 4D ones), no gradients.

Held in the normalised frame stage 05 trained in (x_norm = (x - center) * scale), raw:
means [N,3], log_scales [N,3], quats [N,4] wxyz, opacity_logits [N], sh [N,K,3].

Reading 05_static: checkpoint.pt when it holds the model in the normalised frame
({"model": GaussianModel.state(), "frame": "normalised", "normalization", "config"}), so
the normalisation (and the background colour) 05 really used come with it; else
static.ply, which 05 writes in world units, normalised here with 04's normalization.json.
PLYs written here (static_demoted.ply) are in world units too, like static.ply.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .. import io
from ..errors import DshgsError
from ..raster.sh import degree_from_bases, num_sh_bases
from ..raster.projection import covariance_from_quat_scale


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
        n = t["means"].shape[0]
        sh = t["sh"]
        sh = sh if sh.dim() == 3 else sh.reshape(n, -1, 3)
        return cls(t["means"].reshape(n, 3), t["log_scales"].reshape(n, 3),
                   t["quats"].reshape(n, 4), t["opacity_logits"].reshape(n), sh)

    def arrays(self) -> dict[str, Tensor]:
        """CPU copies of the raw parameters (for checkpoints)."""
        return {k: v.detach().cpu().clone() for k, v in (
            ("means", self.means), ("log_scales", self.log_scales), ("quats", self.quats),
            ("opacity_logits", self.opacity_logits), ("sh", self.sh))}

    @classmethod
    def from_gaussian_params(cls, p: dict) -> "StaticLayer":
        """From dshgs.gaussians.GaussianModel params (means, quats, scales (log),
        opacities (logit), sh0 [N,1,3], shN [N,K-1,3])."""
        sh = torch.cat([p["sh0"], p["shN"]], 1)
        return cls(p["means"].detach().float(), p["scales"].detach().float(),
                   p["quats"].detach().float(), p["opacities"].detach().float(),
                   sh.detach().float())

    def to_gaussian_model(self):
        from ..gaussians.model import GaussianModel

        return GaussianModel({"means": self.means, "quats": self.quats, "scales": self.log_scales,
                              "opacities": self.opacity_logits, "sh0": self.sh[:, :1],
                              "shN": self.sh[:, 1:]}, self.sh_degree)

    def transformed(self, center: np.ndarray, scale: float) -> "StaticLayer":
        """x -> (x - center) * scale (log-scales + log(scale)); with the inverse arguments
        (see `to_world`) it undoes a normalisation."""
        c = torch.as_tensor(np.asarray(center), dtype=torch.float32)
        return StaticLayer((self.means - c) * scale, self.log_scales + math.log(scale),
                           self.quats.clone(), self.opacity_logits.clone(), self.sh.clone())

    def to_world(self, norm) -> "StaticLayer":
        """Normalised -> world units (x / scale + center)."""
        p = StaticLayer(self.means / norm.scale + torch.as_tensor(norm.center, dtype=torch.float32),
                        self.log_scales - math.log(norm.scale), self.quats.clone(),
                        self.opacity_logits.clone(), self.sh.clone())
        return p

    def write_ply(self, path: Path, norm) -> None:
        """A 3DGS PLY in world units (like 05's static.ply)."""
        from ..gaussians.ply import property_names, save_ply

        if len(self) == 0:  # save_ply cannot reshape 0 rows; the header alone is a valid PLY
            names = property_names(3 * (self.sh.shape[1] - 1))
            header = ["ply", "format binary_little_endian 1.0", "element vertex 0"]
            header += [f"property float {n}" for n in names] + ["end_header"]
            with io.atomic_write(path) as tmp:
                Path(tmp).write_bytes(("\n".join(header) + "\n").encode("ascii"))
            return
        save_ply(path, self.to_world(norm).to_gaussian_model())

    def to(self, device) -> "StaticLayer":
        return StaticLayer(*(x.to(device) for x in (self.means, self.log_scales, self.quats,
                                                    self.opacity_logits, self.sh)))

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


@dataclass
class LoadedStatic:
    layer: StaticLayer        # normalised frame
    background: Tensor        # [3] the colour 05 renders behind its Gaussians
    normalization: dict | None  # what 05 used ({"center", "scale"}), when its checkpoint says
    source: str               # "checkpoint.pt" | "static.ply"


def load_static(folder: Path, norm) -> LoadedStatic:
    """The 05_static model in the normalised frame of `norm` (04's normalization.json) or,
    from its checkpoint, the normalisation it was trained in."""
    folder = Path(folder)
    ck = folder / "checkpoint.pt"
    if ck.is_file():
        try:
            blob = torch.load(ck, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - an unreadable checkpoint falls back to the PLY
            blob = {"error": str(e)}
        if isinstance(blob, dict) and blob.get("frame") == "normalised" and "model" in blob:
            try:  # a checkpoint of the wrong layout: name it rather than fail deep inside
                layer = StaticLayer.from_gaussian_params(blob["model"]["params"])
                bg_kind = (blob.get("config") or {}).get("background", "black")
                norm_used = _normalization(blob.get("normalization"))
            except (KeyError, TypeError, AttributeError, RuntimeError, IndexError, ValueError) as e:
                raise DshgsError(f"{ck}: not a 05_static checkpoint ({type(e).__name__}: {str(e)[:80]}); "
                                 "re-run 05_static") from None
            return LoadedStatic(_check(layer, ck), _background(bg_kind), norm_used, "checkpoint.pt")
    ply = folder / "static.ply"
    if not ply.is_file():
        raise DshgsError(f"{folder}: neither checkpoint.pt (normalised frame) nor static.ply; "
                         "re-run 05_static")
    from ..gaussians.ply import load_ply

    model = load_ply(ply)
    layer = StaticLayer.from_gaussian_params(dict(model.params.items()))
    layer = layer.transformed(norm.center, norm.scale)
    return LoadedStatic(_check(layer, ply), torch.zeros(3), None, "static.ply")


def _background(kind: str) -> Tensor:
    return torch.ones(3) if kind == "white" else torch.zeros(3)


def _normalization(d) -> dict | None:
    """The checkpoint's {"center": [3], "scale": s > 0}, checked (ValueError if malformed)."""
    if d is None:
        return None
    center, scale = np.asarray(d["center"], np.float64).reshape(3), float(d["scale"])
    if not (np.all(np.isfinite(center)) and np.isfinite(scale) and scale > 0):
        raise ValueError(f"normalization {d!r:.60} is not finite with scale > 0")
    return d


def _check(layer: StaticLayer, path: Path) -> StaticLayer:
    n = len(layer)
    shapes = [(layer.means, (n, 3)), (layer.log_scales, (n, 3)), (layer.quats, (n, 4)),
              (layer.opacity_logits, (n,))]
    if any(tuple(t.shape) != s for t, s in shapes) or layer.sh.dim() != 3 or layer.sh.shape[0] != n:
        raise DshgsError(f"{path}: Gaussian parameters of inconsistent shapes; re-run 05_static")
    if not all(torch.isfinite(t).all() for t in (layer.means, layer.log_scales, layer.quats,
                                                  layer.opacity_logits, layer.sh)):
        raise DshgsError(f"{path}: non-finite Gaussian parameters; re-run 05_static")
    return layer
