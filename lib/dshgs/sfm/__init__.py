"""Stage 04: structure-from-motion on the static scene (pycolmap), dynamic regions masked out.

    from dshgs.sfm import reconstruct, write_outputs
    result = reconstruct(frames, camera, cfg, work_dir, dynamic_dir=None, log=None)   # cfg: SfmConfig
    counts = write_outputs(result, out_dir)   # sparse/, cameras.json, normalization.json, ...

Modules: config (the typed params), run (the stage end to end), reconstruction (the
decisions), camera (the shared COLMAP camera), masks (03 masks -> COLMAP masks), colmap
(extraction, matching, mapping), frame_select / register (long clips: which frames are
mapped, the others registered afterwards or interpolated), degenerate (fixed / rotating
camera), known_poses (triangulation with given poses), colmap_model (reconstruction <->
arrays), plot (top-down trajectory),
verified (the SfM side of the multi-view verification; the verdict itself is dshgs.motion.multiview).

Names are loaded on first use, so that `from dshgs.sfm.config import ...` (what the stage
module needs at load time) does not import pycolmap.
"""
from __future__ import annotations

from importlib import import_module

_WHERE = {"SfmResult": "reconstruction", "cameras_json": "reconstruction",
          "reconstruct": "reconstruction", "write_outputs": "reconstruction"}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
