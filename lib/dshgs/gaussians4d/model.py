"""The 4D Gaussian model: parameters, activations, initialisation and (de)serialisation.

Parameters (raw, as optimised; activations in brackets):
    means          [N,3]  world position (the static model's frame)
    times          [N]    mean time mu_t, normalised (frame i of F at i / (F - 1))
    log_scales     [N,4]  (exp) standard deviations along the rotated 4D axes
    q_left         [N,4]  (normalised) left quaternion, wxyz
    q_right        [N,4]  (normalised) right quaternion, wxyz; R = M_l(q_l) M_r(q_r)
    opacity_logits [N]    (sigmoid) opacity, multiplied by the marginal p(t) when rendered
    sh             [N,K*(T+1),3] 4D spherindrical harmonics (see sh4d.py)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from . import sh4d, slice_cpp, slicing

PARAM_NAMES = ("means", "times", "log_scales", "q_left", "q_right", "opacity_logits", "sh")


def means4d(p: dict[str, Tensor]) -> Tensor:
    """(x, y, z, t) [N,4] of a parameter dict."""
    return torch.cat([p["means"], p["times"][:, None]], 1)


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


@dataclass
class Gaussians4D:
    """4D Gaussians; `params` maps PARAM_NAMES to leaf tensors (requires_grad when trained)."""

    params: dict[str, Tensor]
    sh_degree: int = 1
    time_degree: int = 0
    time_period: float = 1.0
    extra: dict = field(default_factory=dict)

    # -- construction -----------------------------------------------------------------
    @classmethod
    def empty(cls, sh_degree: int = 1, time_degree: int = 0, time_period: float = 1.0,
              device: str | torch.device = "cpu") -> "Gaussians4D":
        kc = sh4d.num_coefficients(sh_degree, time_degree)
        z = lambda *s: torch.zeros(*s, device=device)  # noqa: E731
        return cls({"means": z(0, 3), "times": z(0), "log_scales": z(0, 4), "q_left": z(0, 4),
                    "q_right": z(0, 4), "opacity_logits": z(0), "sh": z(0, kc, 3)},
                   sh_degree, time_degree, time_period)

    @classmethod
    def from_points(cls, xyz: Tensor, t: Tensor, rgb: Tensor, spatial_std: Tensor | float,
                    time_std: Tensor | float, opacity: float = 0.1, sh_degree: int = 1,
                    time_degree: int = 0, time_period: float = 1.0,
                    velocity: Tensor | None = None) -> "Gaussians4D":
        """One 4D Gaussian per point: xyz [N,3], t [N] (normalised), rgb [N,3] in [0,1],
        spatial_std [N] or float (world units), time_std [N] or float (normalised time).
        Without `velocity`: axis-aligned, identity rotations (no motion until the optimiser
        tilts them); with velocity [N,3]: sheared so the slice moves with it
        (slicing.moving_gaussian), still isotropic std spatial_std at every t."""
        xyz = torch.as_tensor(xyz, dtype=torch.float32)
        n = xyz.shape[0]
        dev = xyz.device
        t = torch.as_tensor(t, dtype=torch.float32, device=dev).reshape(n)
        s = torch.as_tensor(spatial_std, dtype=torch.float32, device=dev).expand(n)
        st = torch.as_tensor(time_std, dtype=torch.float32, device=dev).expand(n)
        log_scales = torch.stack([s, s, s, st], -1).clamp_min(1e-8).log()
        ident = torch.zeros(n, 4, device=dev)
        ident[:, 0] = 1.0
        q_left, q_right = ident.clone(), ident.clone()
        if velocity is not None and n:
            log_scales, q_left, q_right = slicing.moving_gaussian(
                s.clamp_min(1e-8), st.clamp_min(1e-8), torch.as_tensor(velocity, dtype=torch.float32, device=dev))
        kc = sh4d.num_coefficients(sh_degree, time_degree)
        sh = torch.zeros(n, kc, 3, device=dev)
        sh[:, 0] = sh4d.rgb_to_dc(torch.as_tensor(rgb, dtype=torch.float32, device=dev))
        params = {"means": xyz.clone(), "times": t.clone(), "log_scales": log_scales,
                  "q_left": q_left, "q_right": q_right,
                  "opacity_logits": torch.full((n,), _logit(opacity), device=dev), "sh": sh}
        return cls(params, sh_degree, time_degree, time_period)

    # -- views ------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.params["means"].shape[0])

    @property
    def device(self) -> torch.device:
        return self.params["means"].device

    @property
    def opacities(self) -> Tensor:
        return torch.sigmoid(self.params["opacity_logits"])

    def to(self, device) -> "Gaussians4D":
        extra = dict(self.extra)
        if self.rigid is not None:  # the rigid movers go where the layer they are drawn with goes
            extra["rigid"] = self.rigid.to(device)
        return Gaussians4D({k: v.detach().to(device) for k, v in self.params.items()},
                           self.sh_degree, self.time_degree, self.time_period, extra)

    def requires_grad_(self, flag: bool = True) -> "Gaussians4D":
        for k in PARAM_NAMES:
            self.params[k] = self.params[k].detach().requires_grad_(flag)
        return self

    def time_std(self) -> Tensor:
        """sqrt(Sigma_tt) [N]."""
        p = self.params
        return slicing.time_variance(p["log_scales"], p["q_left"], p["q_right"]).sqrt()

    def marginals(self, times: Tensor) -> Tensor:
        """p(t) [N,F] at times [F]."""
        p = self.params
        var = slicing.time_variance(p["log_scales"], p["q_left"], p["q_right"])
        return slicing.marginal(times[None, :], p["times"][:, None], var[:, None])

    def at_time(self, t: float, cull: float = slicing.CULL_THRESHOLD) -> dict[str, Tensor]:
        """The 3D Gaussians to render at normalised time t (those with p(t) >= cull).

        Returns means [M,3], covars [M,3,3], opacities [M] (sigmoid * p(t)), sh [M,K,3],
        index [M] (long, into this model), marginal [M]."""
        p = self.params
        geo = (p["means"], p["times"], p["log_scales"], p["q_left"], p["q_right"])
        if slice_cpp.usable(*geo, t=t):
            # the compiled path: the cull in one pass over all N, then the slice of the
            # kept rows gathered inside the op (its backward writes the dense gradients
            # directly instead of a gather / index_put_ pair per parameter). index_select,
            # not p[k][index]: the same rows, and its gather and backward (index_add_ of
            # distinct rows into zeros, so the same sums) are ~1.7x faster on [N,K,3] sh.
            index = slice_cpp.cull_index(*geo[1:], t, slicing.MIN_TIME_STD, cull)
            mean, cov, marg = slice_cpp.slice_rows(*geo, index, t, slicing.MIN_TIME_STD)
            sel = {k: p[k].index_select(0, index) for k in ("times", "opacity_logits", "sh")}
        else:
            with torch.no_grad():
                var = slicing.time_variance(p["log_scales"], p["q_left"], p["q_right"])
                keep = slicing.marginal(t, p["times"], var) >= cull
                index = torch.nonzero(keep).flatten()
            sel = {k: p[k].index_select(0, index) for k in PARAM_NAMES}
            mean, cov, marg = slicing.slice_at(means4d(sel), sel["log_scales"], sel["q_left"],
                                               sel["q_right"], t)
        sh = sh4d.coefficients_at(sel["sh"], sel["times"], t, self.sh_degree,
                                  self.time_degree, self.time_period)
        return {"means": mean, "covars": cov, "opacities": torch.sigmoid(sel["opacity_logits"]) * marg,
                "sh": sh, "index": index, "marginal": marg}

    # -- editing (no optimiser here; see gaussians/ops.py for the optimiser-aware ones) -
    def subset(self, index: Tensor) -> "Gaussians4D":
        return Gaussians4D({k: self.params[k].detach()[index].clone() for k in PARAM_NAMES},
                           self.sh_degree, self.time_degree, self.time_period, dict(self.extra))

    def parameter_bytes(self) -> int:
        """Bytes of the parameters as stored (float32)."""
        return int(sum(self.params[k].numel() * 4 for k in PARAM_NAMES))

    # -- serialisation ----------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"params": {k: self.params[k].detach().cpu().clone() for k in PARAM_NAMES},
                "sh_degree": self.sh_degree, "time_degree": self.time_degree,
                "time_period": float(self.time_period)}

    @classmethod
    def from_state_dict(cls, d: dict) -> "Gaussians4D":
        return cls({k: d["params"][k].float() for k in PARAM_NAMES}, int(d["sh_degree"]),
                   int(d["time_degree"]), float(d["time_period"]))

    def to_npz(self) -> dict[str, np.ndarray]:
        """The dynamic.npz arrays (see stages/06_dynamic/README.md)."""
        p = {k: self.params[k].detach().cpu().float().numpy() for k in PARAM_NAMES}
        return {"means4d": np.concatenate([p["means"], p["times"][:, None]], 1), "scales4d": p["log_scales"], "q_left": p["q_left"],
                "q_right": p["q_right"], "opacity": p["opacity_logits"], "sh": p["sh"],
                "sh_degree": np.int32(self.sh_degree), "time_degree": np.int32(self.time_degree),
                "time_period": np.float32(self.time_period)}

    @classmethod
    def from_npz(cls, d: dict) -> "Gaussians4D":
        m4 = np.asarray(d["means4d"], np.float32).reshape(-1, 4)
        params = {"means": m4[:, :3], "times": m4[:, 3], "log_scales": d["scales4d"], "q_left": d["q_left"],
                  "q_right": d["q_right"], "opacity_logits": d["opacity"], "sh": d["sh"]}
        model = cls({k: torch.from_numpy(np.ascontiguousarray(v, np.float32)) for k, v in params.items()},
                    int(d["sh_degree"]), int(d["time_degree"]), float(d["time_period"]))
        if len(np.asarray(d.get("rigid_means", np.zeros((0, 3))))):
            from .rigid import RigidLayer  # the rigid movers travel with the 4D layer they are drawn with

            model.extra["rigid"] = RigidLayer.from_npz(d, int(d["n_frames"]), model.sh_degree)
        return model

    @property
    def rigid(self):
        """The rigid movers (gaussians4d/rigid.py) a file or checkpoint brought along, or None;
        render_dynamic and `slice_with_rigid` draw them with the slice."""
        return self.extra.get("rigid")

    def has_content(self) -> bool:
        """4D Gaussians or rigid movers to draw."""
        return len(self) > 0 or (self.rigid is not None and len(self.rigid) > 0)
