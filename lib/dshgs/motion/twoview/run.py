"""Stage 03 end to end: 01's instance masks and 02's matches in, the dynamic masks out.

    counts = run(inputs, out, cfg, ctx)   # inputs: source, 01_sam2, 02_roma; cfg: ClassifyConfig

Outputs (docs/formats.md): masks/, scores.json, pairs.json, densities.png.
"""
from __future__ import annotations

from pathlib import Path

from ... import artifacts, io
from ...errors import DshgsError
from .classify import classify_sequence
from .config import ClassifyConfig
from .outputs import write_result


def run(inputs: dict[str, Path], out: Path, cfg: ClassifyConfig, ctx) -> dict:
    """Decide which instances move and write the artifact into `out`; returns the counts."""
    frames = artifacts.frames(inputs["source"])
    camera = artifacts.camera(inputs["source"])
    id_maps = artifacts.read_id_maps(inputs["01_sam2"])
    if len(id_maps) != len(frames):
        raise DshgsError(f"01_sam2 has {len(id_maps)} masks but the source has {len(frames)} "
                         "frames; re-run 01_sam2 on this source")
    pairs = artifacts.read_pairs(inputs["02_roma"])
    K, known = artifacts.known_K(camera)
    res = classify_sequence(id_maps, pairs, K, K_known=known,
                            frame_size=(int(camera["width"]), int(camera["height"])),
                            image=lambda t: io.read_image(frames[t]), cfg=cfg, log=ctx.log,
                            progress=ctx.progress)
    formed_by = artifacts.instance_sources(inputs["01_sam2"])
    for row in res.scores:  # which cue formed each region (01), beside which test decided it (03)
        row["formed_by"] = formed_by.get(int(row["id"]), "unknown")
    for note in res.notes:
        ctx.log.info("03_classify: %s", note)
    return write_result(res, Path(out), len(frames), progress=ctx.progress)
