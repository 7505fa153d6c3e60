"""Reading stage 01/02 artifacts and writing stage 03's (formats in stages/03_classify/README.md)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import io
from ..errors import DshgsError
from ..match.pairs import check_pair_arrays
from .classify import ClassifyResult
from .plot import plot_densities


def read_id_maps(folder: Path) -> list[np.ndarray]:
    """01_sam2's masks/*.exr -> list of uint32 [h,w] id maps, in frame order."""
    paths = sorted((Path(folder) / "masks").glob("*.exr"))
    if not paths:
        raise DshgsError(f"{folder}/masks has no *.exr id maps; re-run stage 01_sam2")
    out = []
    for p in paths:
        ch = io.read_exr(p)
        if "id" not in ch:
            raise DshgsError(f"{p} has no 'id' channel (has {sorted(ch)}); re-run stage 01_sam2")
        if ch["id"].dtype != np.uint32:  # a float channel could hide NaN, which would cast to id 0
            raise DshgsError(f"{p}: 'id' channel is {ch['id'].dtype}, expected UINT (uint32) instance ids; "
                             f"re-run stage 01_sam2")
        if out and ch["id"].shape != out[0].shape:
            raise DshgsError(f"{p}: id map is {ch['id'].shape[1]}x{ch['id'].shape[0]} but {paths[0].name} is "
                             f"{out[0].shape[1]}x{out[0].shape[0]}; re-run stage 01_sam2")
        out.append(ch["id"])
    return out


def read_pairs(folder: Path) -> list[dict]:
    """02_roma's pairs/*.npz -> [{"i", "j", "ptsA" [N,2], "ptsB" [N,2], "certainty" [N]}]."""
    paths = sorted((Path(folder) / "pairs").glob("*.npz"))
    if not paths:
        raise DshgsError(f"{folder}/pairs has no *.npz; re-run stage 02_roma")
    pairs = []
    for p in paths:
        z = io.read_npz(p)
        i, j = check_pair_arrays(z, p, need_certainty=False)
        pairs.append({"i": i, "j": j, "ptsA": z["ptsA"], "ptsB": z["ptsB"], "certainty": z.get("certainty")})
    return pairs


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
