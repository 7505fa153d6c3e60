"""Stage 04 end to end: cameras and points of the static scene, then the final dynamic masks.

    counts = sfm_stage(frames, camera, out, params, log, classify_dir, instances_dir, pairs_dir)

Inputs by role: the source frames and its camera.json dict, the two-view classification
(03_classify: masks/ and its focal self-calibration; None: nothing counts as dynamic), the
instance masks (01_sam2) and the matches (02_roma) the multi-view verification reads.
Outputs (stages/04_sfm/README.md): sparse/, cameras.json, normalization.json,
registration.json, trajectory.png, masks/, verify.json.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

from .. import io


def sfm_stage(frames: list[Path], camera: dict, out: Path, params: dict, log,
              classify_dir: Path | None, instances_dir: Path | None, pairs_dir: Path | None) -> dict:
    """Reconstruct, verify the masks, write the artifact into `out`; returns the counts."""
    from ..classify.outputs import json_safe
    from ..masks.run import read_id_maps
    from ..match.pairs import read_pairs
    from . import write_outputs
    from .reconstruction import split_timings
    from .refine_masks import reconstruct_verified, write_masks

    dynamic_dir = Path(classify_dir) / "masks" if classify_dir is not None else None
    id_maps = pairs = None
    if dynamic_dir is not None and params.get("verify", True) and instances_dir is not None \
            and pairs_dir is not None:
        id_maps = read_id_maps(instances_dir)
        pairs = read_pairs(pairs_dir)
    focal = None  # 03's focal self-calibration seeds a guessed K (see refine_masks.py)
    if classify_dir is not None and (Path(classify_dir) / "scores.json").is_file():
        calib = io.read_json(Path(classify_dir) / "scores.json").get("focal_self_calibration") or {}
        focal = calib.get("focal")
        if focal:
            log.info("04_sfm: initial focal %.1f px from 03's self-calibration", focal)
    with tempfile.TemporaryDirectory(prefix="dshgs-sfm-") as work:
        res = reconstruct_verified(frames, camera, params, Path(work), dynamic_dir, id_maps, pairs, log,
                                   focal_init=focal)
        counts = write_outputs(res.result, out)
    write_masks(out / "masks", res.masks)
    report, timings = split_timings(json_safe(res.report))  # timings to the manifest: files reproducible
    io.write_json(out / "verify.json", report)
    counts["timings_s"] = {**counts.get("timings_s", {}), "verify": timings}
    vc = res.report.get("counts", {})
    counts.update({"verified_dynamic_regions": vc.get("dynamic"),
                   "verified_static_regions": vc.get("static"),
                   "mask_change": res.report.get("mask_change", {}).get("relative")})
    return counts
