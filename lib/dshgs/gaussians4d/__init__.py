"""4D Gaussians (Yang et al., ICLR 2024) for the dynamic layer of the hybrid scene (stage 06).

    slicing.py       4D rotation from left/right quaternions, Sigma = R S S^T R^T, the
                     conditional 3D Gaussian at time t and the marginal p(t)
    sh4d.py          spherindrical harmonics (SH x cosine time basis), or plain SH
    model.py         Gaussians4D: parameters, init from points, npz/state dict
    init.py          samples under the dynamic masks (hybrid) or SfM points (all4d)
    densify.py       Strategy4D: the densification engine (gaussians/strategy.py) for 4D
                     Gaussians: 4D splits, pruning of the never visible
    demote.py        time-invariant 4D Gaussians -> 3D Gaussians of the static layer
    static_layer.py  the frozen static 3D layer (05's checkpoint or PLY in, PLY out)
    render.py        dynamic, static and joint rendering through dshgs.raster; Eq. 7
"""
from .model import PARAM_NAMES, Gaussians4D
from .slicing import CULL_THRESHOLD, frame_times, marginal, rotation_4d, slice_at

__all__ = ["CULL_THRESHOLD", "PARAM_NAMES", "Gaussians4D", "frame_times", "marginal",
           "rotation_4d", "slice_at"]
