"""Stage 04: structure-from-motion on the static scene (pycolmap), dynamic regions masked out.

    from dshgs.sfm import DEFAULTS, reconstruct, write_outputs
    result = reconstruct(frames, camera, params, work_dir, dynamic_dir=None, log=None)
    counts = write_outputs(result, out_dir)   # sparse/, cameras.json, normalization.json, ...

Modules: camera (the shared COLMAP camera), masks (03 masks -> COLMAP masks), colmap
(extraction, matching, mapping), degenerate (fixed / rotating camera), known_poses
(triangulation with given poses), model (reconstruction <-> arrays), normalize (scene
transform), plot (top-down trajectory), pipeline (the decisions).
"""
from .pipeline import DEFAULTS, SfmResult, cameras_json, check_params, reconstruct, write_outputs

__all__ = ["DEFAULTS", "SfmResult", "cameras_json", "check_params", "reconstruct", "write_outputs"]
