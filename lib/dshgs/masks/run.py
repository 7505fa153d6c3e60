"""Stage 01's entry point: instance masks with ids stable through the clip, written as
EXR id maps (`masks/00000.exr`, channel "id", uint32, 0 = no instance), `instances.json`
and a contact sheet (docs/formats.md; read back by dshgs.artifacts.read_id_maps).

    counts = run(inputs, out, cfg, ctx)      # inputs["source"]; cfg: MasksConfig
"""
from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Callable

import numpy as np

from .. import artifacts, io
from ..errors import DshgsError
from . import contact_sheet, get_backend, load_frames
from .config import MasksConfig
from .select import backend_conf, pick_backend


def run(inputs: dict[str, Path], out: Path, cfg: MasksConfig, ctx) -> dict:
    """Stage 01 (the one contract, dshgs.stage): segment the source's frames, write the artifact."""
    return segment_sequence(artifacts.frames(inputs["source"]), cfg, Path(out), log=ctx.log,
                            progress=ctx.progress)


def segment_sequence(frames: list[Path], cfg: MasksConfig, out: Path, *, log: logging.Logger | None = None,
                     progress: Callable | None = None) -> dict:
    """Run the backend `cfg` picks on `frames` and write the outputs; the manifest counts."""
    log = log or logging.getLogger("dshgs.masks")
    progress = progress or (lambda it, total=None, desc=None: it)
    params = dataclasses.asdict(cfg)  # the backend's options are picked by name (select.py)
    name, why = pick_backend(params)
    log.info("01_sam2: backend %s (%s)", name, why)
    images = load_frames(frames)
    backend = get_backend(name, **backend_conf(name, params))
    res = backend.run(images, progress=progress, log=log)
    for note in res.notes:
        log.info("01_sam2: %s", note)
    ids = res.ids
    if not res.instances:
        raise DshgsError(f"01_sam2: no instances found in any of the {len(images)} frames (they are blank "
                         "or uniform); check the source video (source/frames/*.png)")
    blank = [t for t in range(len(images)) if not ids[t].any()]
    if blank:
        log.warning("01_sam2: %d frame(s) without any instance (e.g. frame %d): blank frames?", len(blank), blank[0])
    (out / "masks").mkdir(parents=True, exist_ok=True)
    for t in progress(range(len(images)), total=len(images), desc="write masks"):
        io.write_exr(out / "masks" / f"{t:05d}.exr", {"id": ids[t].astype(np.uint32)})
    io.write_json(out / "instances.json", {"backend": res.backend, "instances": res.instances})
    io.write_image(out / "contact_sheet.png", contact_sheet(images, ids))
    per_frame = [len(np.unique(ids[t])) - (0 in ids[t]) for t in range(len(images))]
    return {"backend": res.backend, "instances": len(res.instances), "frames": len(images),
            "mean_instances_per_frame": float(np.mean(per_frame))}
