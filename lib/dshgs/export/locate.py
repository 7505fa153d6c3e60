"""Where the export and the report find things: stage artifacts of a plan, their
manifests, and small tolerant readers (a stage that has not run, or wrote a file in an
unexpected shape, gives None rather than an exception)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..io import list_images  # noqa: F401  (the export's readers list through io)
from ..pipeline.runner import SOURCE_STAGE, Plan
from ..pipeline.store import Store

# export item -> candidate (stage, path inside its artifact), first present wins
ITEMS: dict[str, list[tuple[str, str]]] = {
    "masks": [("04_sfm", "masks"), ("03_classify", "masks")],  # 04's: verified final masks
    "background": [("06_dynamic", "background"), ("05_static", "render")],
    "foreground": [("06_dynamic", "foreground")],
    "render": [("06_dynamic", "render"), ("05_static", "render")],
    "cameras.json": [("05_static", "cameras.json"), ("04_sfm", "cameras.json")],  # 05's: refined poses
    "static.ply": [("05_static", "static.ply")],
    "dynamic.npz": [("06_dynamic", "dynamic.npz")],
    "colmap": [("04_sfm", "sparse")],
}


def step_of(p: Plan, stage: str):
    """The plan's Step for `stage` ("source"/"00_source" or "NN_name"), None if absent."""
    name = "source" if stage in ("source", SOURCE_STAGE) else stage
    return next((s for s in p.steps if s.name == name), None)


def artifact_of(p: Plan, store: Store, stage: str) -> Path | None:
    """The complete artifact folder of `stage` for the plan's key, None if not run."""
    step = step_of(p, stage)
    if step is None or not step.cached:
        return None
    return store.artifact(p.dataset, step.folder_name, step.key)


def manifest_of(p: Plan, store: Store, stage: str) -> dict | None:
    step = step_of(p, stage)
    if step is None or not step.cached:
        return None
    return store.manifest(p.dataset, step.folder_name, step.key)


def source_dir(p: Plan, store: Store) -> Path | None:
    """The ingested source artifact (frames/, camera.json), None if not ingested."""
    return artifact_of(p, store, "source")


def not_run_reason(p: Plan, stage: str) -> str:
    """'stage X has not run (why)' for a stage without an artifact."""
    step = step_of(p, stage)
    if step is None:
        return f"stage {stage} has not run (it is not in this pipeline)"
    return f"stage {stage} has not run ({step.reason})"


def read_json_or_none(path: Path | None) -> Any:
    """Parsed JSON, or None when the file is absent or not valid JSON."""
    if path is None or not Path(path).is_file():
        return None
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def ply_vertex_count(path: Path) -> int | None:
    """N of the PLY header's 'element vertex N' (None if absent or not a PLY)."""
    try:
        with open(path, "rb") as f:
            if f.readline().strip() != b"ply":
                return None
            for _ in range(200):
                line = f.readline()
                if not line or line.strip() == b"end_header":
                    break
                parts = line.split()
                if parts[:2] == [b"element", b"vertex"] and len(parts) == 3:
                    return int(parts[2])
    except (OSError, ValueError):
        return None
    return None


# the array whose first axis counts the 4D Gaussians, by likely field name
_NPZ_COUNT_FIELDS = ("means", "mean", "xyz", "mu", "positions", "position", "means3d", "centers")


def npz_gaussian_count(path: Path) -> int | None:
    """Number of Gaussians in dynamic.npz: the first axis of its means-like array."""
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as z:
            for name in _NPZ_COUNT_FIELDS:
                if name in z.files and z[name].ndim >= 1:
                    return int(z[name].shape[0])
    except (OSError, ValueError):
        return None
    return None
