"""Differentiable Gaussian rasteriser: one face (`rasterize`), backends `cpu` (ours:
compiled C++ kernel with a pure-PyTorch fallback) and `gsplat` (CUDA). See README.md."""
from .api import rasterize, select_backend
from .projection import covariance_from_quat_scale, project, quat_to_rotmat

__all__ = ["rasterize", "select_backend", "project", "covariance_from_quat_scale", "quat_to_rotmat"]
