"""summary.json of an export: per stage its cache key, wall seconds, peak memory and the
counts it returned (manifest "result"), plus the headline counts a reader (and `dshgs eval`)
wants, taken from the stages' results where they name them and otherwise counted from the
exported files:

  masks              exported dynamic-mask frames (03)
  instances          instance tracks found by 01
  dynamic_objects    instances 03 called dynamic
  frames             ingested frames; registered_frames: frames 04 gave a pose
  static_gaussians   Gaussians in static.ply (05)
  dynamic_gaussians  4D Gaussians in dynamic.npz (06; 0 when 06 ran and nothing moves)
  psnr               training-view PSNR (dB) of the final render: 06's, else 05's;
                     psnr_static / psnr_dynamic: each stage's own
A count whose stage has not run is null.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ..pipeline.runner import Plan
from ..pipeline.store import Store
from .locate import (artifact_of, list_images, manifest_of, npz_gaussian_count, ply_vertex_count,
                        read_json_or_none)

COUNT_KEYS = ("masks", "instances", "dynamic_objects", "frames", "registered_frames",
              "static_gaussians", "dynamic_gaussians", "psnr", "psnr_static", "psnr_dynamic")
# result keys a stage may use for a count (first present wins)
_RESULT_ALIASES = {
    "instances": ("01_sam2", ("instances", "num_instances", "tracks")),
    "dynamic_objects": ("03_classify", ("dynamic_objects", "dynamic_instances", "dynamic")),
    "registered_frames": ("04_sfm", ("registered_frames", "registered", "num_registered")),
    "static_gaussians": ("05_static", ("static_gaussians", "gaussians", "num_gaussians", "n_gaussians")),
    "dynamic_gaussians": ("06_dynamic", ("dynamic_gaussians", "gaussians_4d", "num_dynamic_gaussians")),
}
PSNR_KEYS = ("psnr", "train_psnr", "psnr_train", "final_psnr", "psnr_render", "render_psnr")


def find_number(obj: Any, keys: tuple[str, ...], depth: int = 3) -> float | int | None:
    """The first numeric value under one of `keys`: top level first, then nested dicts
    (breadth first, at most `depth` levels)."""
    level = [obj]
    for _ in range(depth):
        nxt = []
        for node in level:
            if not isinstance(node, dict):
                continue
            for k in keys:
                v = node.get(k)
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    return v
            nxt.extend(v for v in node.values() if isinstance(v, dict))
        level = nxt
    return None


def summary(p: Plan, store: Store, exported: dict, out_dir: Path | None = None,
            missing: dict | None = None, videos: dict | None = None, stand_ins: dict | None = None) -> dict:
    """The summary.json dict of an export being written into `out_dir`; `stand_ins`: item ->
    why the stage it is normally taken from did not provide it (a later stage's copy was)."""
    stages = {}
    for s in p.steps:
        man = manifest_of(p, store, s.name) if s.cached else None
        stages[s.name] = {"key": s.key, "cached": s.cached,
                          "state": "done" if s.cached else f"not run: {s.reason}",
                          "wall_seconds": (man or {}).get("wall_seconds"),
                          "peak_rss_mb": (man or {}).get("peak_rss_mb"),
                          "counts": (man or {}).get("result", {})}
    return {"dataset": p.dataset, "source": str(p.source_path), "profile": p.profile, "sets": p.sets,
            "exported": exported, "missing": missing or {}, "stand_ins": stand_ins or {}, "stages": stages,
            "counts": counts(p, store, out_dir), "videos": videos or {}, "time": time.time(),
            "date": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def counts(p: Plan, store: Store, out_dir: Path | None) -> dict:
    """The headline counts (see the module docstring); null where the stage has not run."""
    c: dict[str, Any] = {k: None for k in COUNT_KEYS}
    results = {s.name: ((manifest_of(p, store, s.name) or {}).get("result") or {})
               for s in p.steps if s.cached}
    counted_from_files = ("frames", "masks", "psnr", "psnr_static", "psnr_dynamic")
    for res in results.values():  # a stage that names a count exactly wins
        for k, v in res.items():
            if k in c and k not in counted_from_files and c[k] is None and isinstance(v, (int, float)) and not isinstance(v, bool):
                c[k] = v
    for key, (stage, aliases) in _RESULT_ALIASES.items():
        if c[key] is None and stage in results:
            c[key] = find_number(results[stage], aliases, depth=1)

    src = artifact_of(p, store, "source")
    if src is not None:
        c["frames"] = len(list_images(src / "frames"))
    out = Path(out_dir) if out_dir is not None else None
    if out is not None and (out / "masks").is_dir():
        c["masks"] = len(list_images(out / "masks"))
    a01 = artifact_of(p, store, "01_sam2")
    if c["instances"] is None and a01 is not None:
        inst = read_json_or_none(a01 / "instances.json")
        if isinstance(inst, dict) and isinstance(inst.get("instances"), list):
            c["instances"] = len(inst["instances"])
    a03 = artifact_of(p, store, "03_classify")
    if c["dynamic_objects"] is None and a03 is not None:
        scores = read_json_or_none(a03 / "scores.json")
        if isinstance(scores, dict) and isinstance(scores.get("instances"), list):
            c["dynamic_objects"] = sum(1 for r in scores["instances"]
                                       if isinstance(r, dict) and r.get("verdict") == "dynamic")
    if out is not None and (out / "cameras.json").is_file():
        cams = read_json_or_none(out / "cameras.json")
        if isinstance(cams, dict) and isinstance(cams.get("frames"), list):
            c["registered_frames"] = sum(1 for f in cams["frames"]
                                         if isinstance(f, dict) and f.get("world_to_camera") is not None)
    if c["static_gaussians"] is None and out is not None and (out / "static.ply").is_file():
        c["static_gaussians"] = ply_vertex_count(out / "static.ply")
    if c["dynamic_gaussians"] is None and "06_dynamic" in results:
        npz = out / "dynamic.npz" if out is not None else None
        c["dynamic_gaussians"] = npz_gaussian_count(npz) if npz is not None and npz.is_file() else 0

    for stage, key in (("05_static", "psnr_static"), ("06_dynamic", "psnr_dynamic")):
        art = artifact_of(p, store, stage)
        if art is not None and c[key] is None:
            v = find_number(read_json_or_none(art / "metrics.json"), PSNR_KEYS)
            c[key] = v if v is not None else find_number(results.get(stage, {}), PSNR_KEYS, depth=1)
    if c["psnr"] is None:
        c["psnr"] = c["psnr_dynamic"] if c["psnr_dynamic"] is not None else c["psnr_static"]
    return c
