"""Writing stage 03's artifact (formats: docs/formats.md; its readers: dshgs.artifacts)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ... import io
from .classify import ClassifyResult
from .plot import plot_densities


def write_result(result: ClassifyResult, out: Path, frames: int, progress=lambda it, **kw: it
                 ) -> dict:
    """masks/{t:05d}.png (0/255 uint8 [H,W]), scores.json, pairs.json (undefined numbers as
    null), densities.png.
    Returns counts for the manifest."""
    out = Path(out)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    dyn_px = 0
    for t in progress(range(frames), total=frames, desc="write masks"):
        m = result.mask(t)
        dyn_px += int(m.sum())
        io.write_mask(out / "masks" / f"{t:05d}.png", m)
    io.write_json(out / "scores.json", io.json_safe({"criterion": result.params.criterion,
                                                  "params": dataclasses.asdict(result.params),
                                                  "notes": result.notes,
                                                  "focal_self_calibration": result.focal,
                                                  "counts": verdict_counts(result.scores),
                                                  "instances": result.scores}))
    io.write_json(out / "pairs.json", io.json_safe({"pairs": result.pairs}))
    plot_densities(result.scores, result.params, out / "densities.png")
    models = [p["model"] for p in result.pairs]
    return {"instances": len(result.scores), "dynamic_instances": len(result.dynamic),
            "undecided_instances": verdict_counts(result.scores)["undecided"],
            "dynamic_px_per_frame": dyn_px / max(frames, 1),
            "pairs": len(models), "pairs_homography": models.count("homography"),
            "pairs_unusable": models.count("unusable"),
            "focal_self_calibrated": None if not result.focal else result.focal["focal"]}


def verdict_counts(scores: list[dict]) -> dict:
    """{"dynamic", "static", "undecided"}: instances per verdict. Undecided ones (too few
    matches to judge) are written as static: no evidence is not motion."""
    verdicts = [r["verdict"] for r in scores]
    return {v: verdicts.count(v) for v in ("dynamic", "static", "undecided")}
