"""Stage 03 end to end: 01's instance masks and 02's matches in, the dynamic masks out.

    counts = classify_stage(frames, camera, masks_dir, pairs_dir, out, params, log, progress)

Inputs by role: the source frames and its camera.json dict, the instance-mask artifact
(01_sam2), the match artifact (02_roma). Outputs (stages/03_classify/README.md): masks/,
scores.json, pairs.json, densities.png.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ... import io
from ...errors import DshgsError
from . import classify_sequence
from ...masks.run import read_id_maps
from ...match.pairs import read_pairs
from .outputs import write_result


def classify_stage(frames: list[Path], camera: dict, masks_dir: Path, pairs_dir: Path, out: Path,
                   params: dict, log, progress=None) -> dict:
    """Decide which instances move and write the artifact into `out`; returns the counts."""
    id_maps = read_id_maps(masks_dir)
    if len(id_maps) != len(frames):
        raise DshgsError(f"01_sam2 has {len(id_maps)} masks but the source has {len(frames)} "
                         "frames; re-run 01_sam2 on this source")
    pairs = read_pairs(pairs_dir)
    known = camera.get("K_source") == "source" and camera.get("K") is not None
    K = np.asarray(camera["K"], np.float64) if camera.get("K") is not None else None
    res = classify_sequence(id_maps, pairs, K, K_known=known,
                            frame_size=(int(camera["width"]), int(camera["height"])),
                            image=lambda t: io.read_image(frames[t]), params=params, log=log,
                            progress=progress)
    for note in res.notes:
        log.info("03_classify: %s", note)
    return write_result(res, out, len(frames), progress=progress)
