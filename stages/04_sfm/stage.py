"""Stage 04: cameras and sparse points of the static scene (paper §3.3 "Initialization":
masked images -> COLMAP), with the dynamic masks of stage 03 keeping SIFT off moving objects;
then every region verified against the reconstructed static scene over many frames, and the
final dynamic masks written here (`masks/`: what 05, 06 and the export read)."""
from __future__ import annotations

import tempfile
from pathlib import Path

from dshgs.sfm import DEFAULTS
from dshgs.sfm.verify import VERIFY_DEFAULTS, check_verify_params

VERSION = 3
INPUTS = ["source", "01_sam2", "02_roma", "03_classify"]
OUTPUTS = ["sparse/", "cameras.json", "normalization.json", "registration.json", "trajectory.png",
           "masks/", "verify.json"]
# every param and its default: lib/dshgs/sfm/pipeline.py (SfM) and lib/dshgs/sfm/verify.py
PARAMS = {**DEFAULTS, **VERIFY_DEFAULTS}


def check_params(params: dict) -> None:
    check_verify_params(params)


def run(ctx) -> dict:
    from dshgs import io
    from dshgs.classify.artifacts import json_safe, read_id_maps, read_pairs
    from dshgs.sfm import write_outputs
    from dshgs.sfm.pipeline import split_timings
    from dshgs.sfm.refine_masks import reconstruct_verified, write_masks

    # Without 03_classify (tests, or a pipeline that skips it) nothing counts as dynamic.
    classify = ctx.inputs.get("03_classify")
    dynamic_dir = Path(classify) / "masks" if classify is not None else None
    id_maps = pairs = None
    if dynamic_dir is not None and ctx.params.get("verify", True):
        if ctx.inputs.get("01_sam2") is not None and ctx.inputs.get("02_roma") is not None:
            id_maps = read_id_maps(ctx.inputs["01_sam2"])
            pairs = read_pairs(ctx.inputs["02_roma"])
    focal = None  # 03's focal self-calibration seeds a guessed K (see refine_masks.py)
    if classify is not None and (Path(classify) / "scores.json").is_file():
        calib = io.read_json(Path(classify) / "scores.json").get("focal_self_calibration") or {}
        focal = calib.get("focal")
        if focal:
            ctx.log.info("04_sfm: initial focal %.1f px from 03's self-calibration", focal)
    with tempfile.TemporaryDirectory(prefix="dshgs-sfm-") as work:
        out = reconstruct_verified(ctx.frames, ctx.camera, ctx.params, Path(work), dynamic_dir,
                                   id_maps, pairs, ctx.log, focal_init=focal)
        counts = write_outputs(out.result, ctx.out)
    write_masks(ctx.out / "masks", out.masks)
    report, timings = split_timings(json_safe(out.report))  # timings to the manifest: files reproducible
    io.write_json(ctx.out / "verify.json", report)
    counts["timings_s"] = {**counts.get("timings_s", {}), "verify": timings}
    vc = out.report.get("counts", {})
    counts.update({"verified_dynamic_regions": vc.get("dynamic"),
                   "verified_static_regions": vc.get("static"),
                   "mask_change": out.report.get("mask_change", {}).get("relative")})
    return counts
