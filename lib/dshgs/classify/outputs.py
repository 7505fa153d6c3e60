"""Writing stage 03's artifact (formats in stages/03_classify/README.md). The readers of
01's and 02's artifacts live with their code: masks.run.read_id_maps, match.pairs.read_pairs."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import io
from .classify import ClassifyResult
from .plot import plot_densities


def json_safe(obj):
    """A copy of `obj` (dicts, lists, numbers) with every non-finite float (nan, inf: an
    undefined ratio, an unmeasured parallax) as None, written as JSON null; numpy scalars
    become Python numbers."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    return obj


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
    io.write_json(out / "scores.json", json_safe({"criterion": result.params["criterion"],
                                                  "params": result.params,
                                                  "notes": result.notes,
                                                  "focal_self_calibration": result.focal,
                                                  "instances": result.scores}))
    io.write_json(out / "pairs.json", json_safe({"pairs": result.pairs}))
    plot_densities(result.scores, result.params, out / "densities.png")
    models = [p["model"] for p in result.pairs]
    return {"instances": len(result.scores), "dynamic_instances": len(result.dynamic),
            "dynamic_px_per_frame": dyn_px / max(frames, 1),
            "pairs": len(models), "pairs_homography": models.count("homography"),
            "pairs_unusable": models.count("unusable"),
            "focal_self_calibrated": None if not result.focal else result.focal["focal"]}


def describe(folder: Path) -> dict:
    """What a 03_classify artifact says about itself, for the report (never raises):
    {"criterion", "params" (scores.json's), "instances" (rows with a dict each), "notes",
    "pair_models" (one model name per pair), "picture" (densities.png or None)}."""
    scores = io.read_json_record(Path(folder) / "scores.json") or {}
    pairs = io.read_json_record(Path(folder) / "pairs.json") or {}
    rows = pairs.get("pairs") if isinstance(pairs.get("pairs"), list) else []
    inst = scores.get("instances") if isinstance(scores.get("instances"), list) else []
    pic = Path(folder) / "densities.png"
    return {"criterion": scores.get("criterion") if isinstance(scores.get("criterion"), str) else None,
            "params": scores.get("params") if isinstance(scores.get("params"), dict) else {},
            "instances": [x for x in inst if isinstance(x, dict)],
            "notes": [n for n in scores.get("notes") or [] if isinstance(n, str)],
            "pair_models": [str(q.get("model")) for q in rows if isinstance(q, dict) and q.get("model") is not None],
            "picture": pic if pic.is_file() else None}
