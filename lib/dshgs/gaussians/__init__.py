"""3D Gaussians: model and optimisers (`model`), SH (`sh`), densification (`strategy`, the
engine the 4D Gaussians share, on the row edits of `ops` and `surgery`), 3DGS PLY files (`ply`)."""
from .model import GaussianModel, knn_mean_distance, load_checkpoint, save_checkpoint
from .ply import load_ply, save_ply
from .strategy import DefaultStrategy

__all__ = ["GaussianModel", "knn_mean_distance", "load_checkpoint", "save_checkpoint",
           "load_ply", "save_ply", "DefaultStrategy"]
