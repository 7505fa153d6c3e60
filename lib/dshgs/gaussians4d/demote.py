"""Demotion of time-invariant 4D Gaussians to 3D ones (after Hybrid 3D-4DGS, Oh et al. 2025).

A 4D Gaussian is time-invariant over the clip, and costs 4D parameters for nothing, when
  1. its temporal standard deviation sqrt(Sigma_tt) is at least `time_scale` x the clip
     span (1 in normalised time),
  2. its marginal hardly changes over the clip: min_f p(t_f) >= `min_marginal_ratio` x
     max_f p(t_f) (a long Gaussian centred far outside the clip still fades in), and
  3. its sliced mean moves less than `motion` x its sliced spatial std (sqrt of the mean
     eigenvalue of Sigma|t) over the whole clip.
Such a Gaussian becomes the 3D Gaussian it slices to at mid-clip (Sigma|t does not depend
on t), with opacity sigmoid(o) x the mean of p(t) over the frames and the SH averaged over
the frames' time bases.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..raster.sh import num_sh_bases
from . import sh4d, slicing
from .model import Gaussians4D, means4d
from .static_layer import StaticLayer


@dataclass
class DemoteConfig:
    time_scale: float = 1.0
    min_marginal_ratio: float = 0.5
    motion: float = 0.5


@torch.no_grad()
def time_invariant(model: Gaussians4D, times: Tensor, cfg: DemoteConfig = DemoteConfig()) -> Tensor:
    """bool [N]: the Gaussians that meet the three conditions above. times [F] normalised."""
    if len(model) == 0:
        return torch.zeros(0, dtype=torch.bool, device=model.device)
    p = model.params
    span = float(times.max() - times.min()) if times.numel() > 1 else 1.0
    span = max(span, 1e-6)
    long_lived = model.time_std() >= cfg.time_scale * span
    marg = model.marginals(times.to(model.device))
    steady = marg.min(1).values >= cfg.min_marginal_ratio * marg.max(1).values
    vel = slicing.velocity(p["log_scales"], p["q_left"], p["q_right"])
    _, cov, _ = slicing.slice_at(means4d(p), p["log_scales"], p["q_left"], p["q_right"], 0.5)
    std = torch.sqrt(torch.diagonal(cov, dim1=-2, dim2=-1).sum(-1).clamp_min(0) / 3.0)
    still = vel.norm(dim=-1) * span <= cfg.motion * std
    return long_lived & steady & still


def rotmat_to_quat(R: Tensor) -> Tensor:
    """wxyz unit quaternions [N,4] of rotation matrices [N,3,3] (Shepperd's method)."""
    m = R
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cands = torch.stack([
        torch.stack([1 + tr, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1),
        torch.stack([m[:, 2, 1] - m[:, 1, 2], 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
                     m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0]], -1),
        torch.stack([m[:, 0, 2] - m[:, 2, 0], m[:, 0, 1] + m[:, 1, 0],
                     1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], m[:, 1, 2] + m[:, 2, 1]], -1),
        torch.stack([m[:, 1, 0] - m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1],
                     1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2]], -1),
    ], 1)  # [N,4 candidates,4]; candidate j is 4 q_j * q (largest |q_j| is the stable one)
    diag = torch.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], -1)
    best = diag.argmax(-1)
    q = cands[torch.arange(R.shape[0]), best]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.where(q[:, :1] < 0, -q, q)


@torch.no_grad()
def to_static(model: Gaussians4D, index: Tensor, times: Tensor) -> StaticLayer:
    """The 3D Gaussians (a StaticLayer) that Gaussians `index` of `model` slice to."""
    p = {k: v.detach()[index] for k, v in model.params.items()}
    n = int(index.numel())
    if n == 0:
        return StaticLayer.empty(model.sh_degree)
    mean, cov, _ = slicing.slice_at(means4d(p), p["log_scales"], p["q_left"], p["q_right"], 0.5)
    evals, evecs = torch.linalg.eigh(cov.double())
    det = torch.linalg.det(evecs)
    evecs[:, :, 0] *= torch.sign(det)[:, None]  # a proper rotation (det +1)
    quats = rotmat_to_quat(evecs.float())
    log_scales = 0.5 * evals.clamp_min(1e-16).log().float()
    var_t = slicing.time_variance(p["log_scales"], p["q_left"], p["q_right"])
    marg = slicing.marginal(times.to(mean.device)[None], p["times"][:, None], var_t[:, None])
    opacity = (torch.sigmoid(p["opacity_logits"]) * marg.mean(1)).clamp(1e-6, 1 - 1e-6)
    sh = sh4d.mean_coefficients(p["sh"], p["times"], times.to(mean.device),
                                model.sh_degree, model.time_degree, model.time_period)
    assert sh.shape[1] == num_sh_bases(model.sh_degree)
    return StaticLayer(mean, log_scales, quats, torch.logit(opacity), sh.contiguous())
