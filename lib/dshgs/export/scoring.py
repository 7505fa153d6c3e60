"""Evaluation for the report: when the run's source has ground truth (a scene layout with
masks/, background/ or cameras.json; DAVIS masks; Waymo dynamic masks), write it aligned
with the ingested frames (the same kept frames, the same size) as a scene folder and run
`dshgs.eval.score_export.evaluate` of the export against it. Aligning through the source
options means a subsampled or resized run is scored against the right frames, unlike
`dshgs eval DIR --gt SCENE_DIR`, which pairs frames by index.
"""
from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .. import io
from ..pipeline.runner import Plan
from ..pipeline.store import Store
from .locate import list_images, source_dir

log = logging.getLogger("dshgs.export")


def write_aligned_ground_truth(p: Plan, store: Store, dest: Path) -> tuple[Path | None, str]:
    """Write frames/ (the ingested ones), masks/, background/, cameras.json of the source's
    ground truth into `dest`. Returns (dest, "") or (None, why there is nothing to score)."""
    from ..sources.ground_truth import load_ground_truth

    src = source_dir(p, store)
    if src is None:
        return None, "the source has not been ingested"
    frames = list_images(src / "frames")
    try:
        gt = load_ground_truth(p.source_path, p.step("source").params)
    except Exception as e:  # any source problem: the report says so instead of failing
        return None, f"ground truth of {p.source_path} could not be read ({type(e).__name__}: {e})"
    if not (gt.has_masks or gt.has_background or gt.has_cameras):
        return None, f"the source {p.source_path} has no ground truth (no masks/, background/ or cameras.json)"
    if gt.num_frames != len(frames):
        return None, (f"ground truth has {gt.num_frames} frames but {len(frames)} were ingested; "
                      "re-run the source stage")
    dest = Path(dest)
    (dest / "frames").mkdir(parents=True, exist_ok=True)
    for f in frames:
        shutil.copy2(f, dest / "frames" / f.name)
    for i, f in enumerate(frames):
        if gt.has_masks and (m := gt.read_mask(i)) is not None:
            io.write_mask(dest / "masks" / f.name, m)
        if gt.has_background and (b := gt.read_background(i)) is not None:
            io.write_image(dest / "background" / f.name, b)
    if gt.has_cameras:
        io.write_json(dest / "cameras.json", {
            "width": gt.width, "height": gt.height,
            "K": None if gt.K is None else np.asarray(gt.K).tolist(),
            "frames": [{"file": f"frames/{f.name}",
                        "world_to_camera": None if w is None else np.asarray(w).tolist()}
                       for f, w in zip(frames, gt.world_to_camera)]})
    return dest, ""


def evaluate_export(out_dir: Path, p: Plan, store: Store) -> tuple[dict | None, str]:
    """evaluate(out_dir, aligned GT) -> (result, "") or (None, why not)."""
    from ..eval.score_export import evaluate

    with tempfile.TemporaryDirectory(prefix="dshgs-report-gt-") as tmp:
        gt, why = write_aligned_ground_truth(p, store, Path(tmp) / "gt")
        if gt is None:
            return None, why
        try:
            return evaluate(out_dir, gt), ""
        except Exception as e:
            log.warning(f"report: evaluation failed: {type(e).__name__}: {e}")
            return None, f"evaluation failed: {type(e).__name__}: {e}"
