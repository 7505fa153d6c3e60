"""`dshgs export`: the results of a run in the documented export layout
(see ../shared/spec/interfaces.md, "Export layout", and the README).

Each export item comes from one stage's artifact; an item whose stage has not run (or, for
the foreground, found nothing dynamic) is simply absent, and summary.json says which.
"""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from ..errors import DshgsError
from ..pipeline.runner import SOURCE_STAGE, Plan
from ..pipeline.store import Store, write_json_atomic

# export item -> candidate (stage, path inside its artifact), first present wins
ITEMS: dict[str, list[tuple[str, str]]] = {
    "masks": [("03_classify", "masks")],
    "background": [("06_dynamic", "background"), ("05_static", "renders")],
    "foreground": [("06_dynamic", "foreground")],
    "render": [("06_dynamic", "render"), ("05_static", "renders")],
    "cameras.json": [("04_sfm", "cameras.json")],
    "static.ply": [("05_static", "static.ply")],
    "dynamic.npz": [("06_dynamic", "dynamic.npz")],
    "colmap": [("04_sfm", "sparse")],
}
VIDEOS = {"input": None, "render": "render", "background": "background", "foreground": "foreground"}


def _artifact(p: Plan, store: Store, stage: str) -> Path | None:
    step = next((s for s in p.steps if s.name == stage or (stage == SOURCE_STAGE and s.name == "source")), None)
    if step is None or not step.cached:
        return None
    return store.artifact(p.dataset, stage, step.key)


def export(p: Plan, store: Store, out: Path) -> Path:
    """Copy every available result into `out` (written to a temp folder, then renamed)."""
    if not any(s.cached for s in p.steps if s.name != "source"):
        raise DshgsError(f"{p.dataset}: nothing has run yet; run `dshgs run {p.source_path} --name {p.dataset}` first")
    out = Path(out)
    tmp = out.with_name(f".{out.name}.tmp-export")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    exported = {}
    for item, candidates in ITEMS.items():
        for stage, rel in candidates:
            art = _artifact(p, store, stage)
            if art is None or not (art / rel).exists():
                continue
            src = art / rel
            if src.is_dir():
                shutil.copytree(src, tmp / item)
            else:
                shutil.copy2(src, tmp / item)
            exported[item] = f"{stage}/{rel}"
            break
    source = _artifact(p, store, SOURCE_STAGE)
    _write_videos(tmp, source, exported)
    write_json_atomic(tmp / "summary.json", summary(p, store, exported))
    try:
        from .report import write_report

        write_report(tmp, p, store)
    except ImportError:
        pass
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return out


def summary(p: Plan, store: Store, exported: dict) -> dict:
    """Per stage: cache key, wall seconds, peak memory and the stage's counts."""
    stages = {}
    counts = {"masks": None, "dynamic_objects": None, "registered_frames": None,
              "static_gaussians": None, "dynamic_gaussians": None, "psnr": None}
    for s in p.steps:
        folder = SOURCE_STAGE if s.name == "source" else s.name
        man = store.manifest(p.dataset, folder, s.key) if s.cached else None
        stages[s.name] = {"key": s.key, "cached": s.cached,
                          "wall_seconds": man and man.get("wall_seconds"),
                          "peak_rss_mb": man and man.get("peak_rss_mb"),
                          "counts": (man or {}).get("result", {})}
        for k, v in ((man or {}).get("result") or {}).items():
            if k in counts:
                counts[k] = v
    return {"dataset": p.dataset, "source": str(p.source_path), "profile": p.profile,
            "exported": exported, "stages": stages, "counts": counts, "time": time.time()}


def _write_videos(out: Path, source: Path | None, exported: dict) -> None:
    import cv2
    import numpy as np

    folders = {"input": source / "frames" if source else None}
    for name, item in VIDEOS.items():
        if item:
            folders[name] = out / item if item in exported else None
    fps = 10.0
    if source and (source / "camera.json").exists():
        fps = float(json.loads((source / "camera.json").read_text()).get("fps") or 10.0)
    for name, folder in folders.items():
        if folder is None or not folder.is_dir():
            continue
        files = sorted(folder.glob("*.png"))
        if not files:
            continue
        (out / "videos").mkdir(exist_ok=True)
        first = cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED)
        h, w = first.shape[:2]
        writer = cv2.VideoWriter(str(out / "videos" / f"{name}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if img.ndim == 3 and img.shape[2] == 4:  # RGBA layer: composite on a checkerboard-free grey
                a = img[..., 3:4].astype(np.float32) / 255
                img = (img[..., :3] * a + 128 * (1 - a)).astype(np.uint8)
            elif img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            writer.write(img)
        writer.release()
