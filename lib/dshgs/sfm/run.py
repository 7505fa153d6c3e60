"""Stage 04 end to end: cameras and points of the static scene, then the final dynamic masks.

    counts = run(inputs, out, cfg, ctx)   # inputs: source, 01_sam2, 02_roma, 03_classify; cfg: SfmConfig

Inputs by role: the source frames and its camera.json, the two-view classification
(03_classify: masks/, its focal self-calibration and, for verify_regions=fine, the params it
ran with; absent: nothing counts as dynamic), the instance masks (01_sam2) and the matches
(02_roma) the multi-view verification reads. Outputs (docs/formats.md): sparse/,
cameras.json, normalization.json, registration.json, trajectory.png, masks/, verify.json,
rigid.json.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

from .. import artifacts, io
from .config import SfmConfig


def run(inputs: dict[str, Path], out: Path, cfg: SfmConfig, ctx) -> dict:
    """Reconstruct, verify the masks, write the artifact into `out`; returns the counts."""
    from ..motion.multiview import rigid_movers
    from ..motion.twoview.config import ClassifyConfig
    from . import write_outputs
    from .focal_profile import judge_focal
    from .reconstruction import split_timings
    from .verified import reconstruct_verified, write_masks

    log, out = ctx.log, Path(out)
    frames, camera = artifacts.frames(inputs["source"]), artifacts.camera(inputs["source"])
    classify_dir = inputs.get("03_classify")
    dynamic_dir = artifacts.two_view_masks_dir(classify_dir)
    id_maps = pairs = regions = None
    if dynamic_dir is not None and cfg.verify and "01_sam2" in inputs and "02_roma" in inputs:
        id_maps = artifacts.read_id_maps(inputs["01_sam2"])
        pairs = artifacts.read_pairs(inputs["02_roma"])
        if cfg.verify_regions == "fine":  # 03's candidates, as 03 drew them
            regions = artifacts.stage_params(classify_dir, ClassifyConfig, "03_classify")
    focal = artifacts.focal_self_calibration(classify_dir)  # seeds a guessed K (sfm/verified.py)
    if focal:
        log.info("04_sfm: initial focal %.1f px from 03's self-calibration", focal)
    with tempfile.TemporaryDirectory(prefix="dshgs-sfm-") as work:
        res = reconstruct_verified(frames, camera, cfg, Path(work), dynamic_dir, id_maps, pairs, log,
                                   focal_init=focal, regions=regions)
        attempts = res.report.get("focal_attempts") or [{}]
        judge_focal(res.result, cfg, log, attempts[-1].get("focal_init_px"))
        counts = write_outputs(res.result, out, image_dir=frames[0].parent)
    write_masks(out / "masks", res.masks)
    # always written: a consumer (06) needs no existence check; no objects when none was fitted
    rigid = res.rigid or rigid_movers.empty(len(frames))
    rigid_movers.write_rigid(out / "rigid.json", rigid)
    report, timings = split_timings(io.json_safe(res.report))  # timings to the manifest: files reproducible
    io.write_json(out / "verify.json", report)
    counts["timings_s"] = {**counts.get("timings_s", {}), "verify": timings, "rigid": rigid["seconds"]}
    vc = res.report.get("counts", {})
    counts.update({"verified_dynamic_regions": vc.get("dynamic"),
                   "verified_static_regions": vc.get("static"),
                   "mask_change": res.report.get("mask_change", {}).get("relative"),
                   "rigid_objects": sum(o["verdict"] == "rigid" for o in rigid["objects"])})
    return counts
