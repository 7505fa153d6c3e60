"""Evaluation: mask, image and pose metrics, and `dshgs eval` over an export folder."""
from .score_export import eval_command, evaluate, format_table, write_json
from .metrics import boundary_f, boundary_prf, jaccard, psnr, seg2bmap, ssim, ssim_map
from .pose import pose_errors, umeyama_sim3

__all__ = [
    "boundary_f", "boundary_prf", "eval_command", "evaluate", "format_table", "jaccard",
    "pose_errors", "psnr", "seg2bmap", "ssim", "ssim_map", "umeyama_sim3", "write_json",
]
