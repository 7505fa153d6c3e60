"""The export items other tools open, derived from the copied stage items (see
`splats.py`, `colmap_output.py`, `transforms.py` for each format).

Each derived item is best effort: a failure is logged and listed in summary.json's
"missing" with its reason, and the items it came from stay exported as they were.
"""
from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

from ..pipeline.runner import Plan
from ..pipeline.store import Store
from .locate import artifact_of, source_dir

log = logging.getLogger("dshgs.export")


def derive_tool_items(p: Plan, store: Store, tmp: Path, exported: dict, missing: dict,
                      sliced: bool = False, spz: bool = False) -> None:
    """Rewrite static.ply / dynamic.npz in place and add colmap/sparse/0, colmap/images,
    colmap/masks, transforms.json (and sliced/) to the export being written in `tmp`."""
    from . import splats

    dyn = artifact_of(p, store, "06_dynamic")
    static = None
    if "static.ply" in exported:
        demoted = dyn / "static_demoted.ply" if dyn is not None else None
        static, n_demoted = _attempt(missing, "static.ply (merged)", splats.merged_static,
                                     tmp / "static.ply", demoted) or (None, 0)
        if static is not None and n_demoted:
            splats.write_layer_ply(tmp / "static.ply", static)
            exported["static.ply"] += " + 06_dynamic/static_demoted.ply"
            log.info(f"export: static.ply = 05's static Gaussians + {n_demoted} demoted by 06")
    dynamic = None
    if "dynamic.npz" in exported:
        d = _attempt(missing, "dynamic.npz (world units)", splats.world_npz, tmp / "dynamic.npz", _fps(p, store))
        if d is not None:
            from .. import io
            from ..gaussians4d.model import Gaussians4D

            io.write_npz(tmp / "dynamic.npz", d)
            exported["dynamic.npz"] += " (world units)"
            dynamic = Gaussians4D.from_npz(d)
        else:
            log.warning("export: 06's dynamic.npz is not in the documented format; copied as it is")
    if "colmap" in exported:
        _colmap(p, store, tmp, exported, missing)
    if sliced or spz:
        n = len(list((source_dir(p, store) or tmp / "-").glob("frames/*.png")))
        if static is None:
            missing["sliced"] = "no static.ply to slice with (05_static has not run)"
            return
        (tmp / "sliced").mkdir()
        for fmt in ("ply",) * sliced + ("spz",) * spz:
            splats.write_sliced(tmp / "sliced", static, dynamic, n, fmt=fmt)
        exported["sliced"] = f"static.ply + dynamic.npz sliced at {n} frame times"
    if spz:
        from .spz import write_spz

        write_spz(tmp / "static.spz", static)
        exported["static.spz"] = "static.ply as SPZ"


def _colmap(p: Plan, store: Store, tmp: Path, exported: dict, missing: dict) -> None:
    from .colmap_output import write_colmap_project
    from .transforms import write_transforms

    src = source_dir(p, store)
    masks = tmp / "masks" if (tmp / "masks").is_dir() else None  # the exported (final) dynamic masks
    info = _attempt(missing, "colmap/sparse/0", write_colmap_project, tmp / "colmap",
                    tmp / "colmap", src / "frames", masks, refined_poses(tmp / "cameras.json"))
    if info is None:
        return
    if "skipped" in info:
        missing["colmap/sparse/0"] = info["skipped"]
        for sub in ("sparse", "images", "masks"):
            shutil.rmtree(tmp / "colmap" / sub, ignore_errors=True)
        return
    how = f"{info['source_model']} undistorted to {info['model']}" if info["undistorted"] else info["model"]
    refined = f", {info['poses_refined']} poses as 05 refined them" if info.get("poses_refined") else ""
    exported["colmap/sparse/0"] = f"04_sfm/sparse ({how}, {info['images']} images{refined})"
    if _attempt(missing, "transforms.json", write_transforms, tmp, tmp / "colmap") is not None:
        exported["transforms.json"] = "colmap/sparse/0 (nerfstudio format)"


def refined_poses(cameras_json: Path) -> dict:
    """Frame file name -> world_to_camera of the exported cameras.json's frames that 05
    refined ("pose_refined"); {} without such a file (04's poses stand)."""
    from .. import io

    if not cameras_json.is_file():
        return {}
    frames = io.read_json(cameras_json).get("frames") or []
    return {Path(f["file"]).name: f["world_to_camera"] for f in frames
            if isinstance(f, dict) and f.get("pose_refined") and f.get("world_to_camera") is not None}


def _attempt(missing: dict, item: str, fn, *args):
    """fn(*args), or None with the reason in `missing` when it fails."""
    try:
        return fn(*args)
    except Exception as e:  # noqa: BLE001 - one derived item must not cost the whole export
        log.warning(f"export: {item} could not be written: {type(e).__name__}: {e}")
        missing[item] = f"could not be written: {type(e).__name__}: {e}"
        return None


def _fps(p: Plan, store: Store) -> float | None:
    src = source_dir(p, store)
    try:
        return float(json.loads((src / "camera.json").read_text()).get("fps") or 0) or None
    except (OSError, ValueError, TypeError, AttributeError):
        return None
