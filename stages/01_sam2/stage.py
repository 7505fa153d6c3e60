"""Stage 01: temporally consistent instance masks (paper §3.1 "Mask initialization")."""
from __future__ import annotations

import numpy as np

from dshgs import io
from dshgs.errors import DshgsError
from dshgs.masks import contact_sheet, get_backend, load_frames
from dshgs.masks.select import backend_conf, pick_backend

VERSION = 1
INPUTS = ["source"]
OUTPUTS = ["masks/", "instances.json", "contact_sheet.png"]
PARAMS = {
    "backend": "auto",            # auto | sam2 | sam2-onnx | classical
    # automatic mask generation (sam2, sam2-onnx); the paper uses 64 points per side
    "points_per_side": 16,
    "points_per_batch": 128,
    "crop_n_layers": 1,
    "pred_iou_thresh": 0.8,
    "stability_score_thresh": 0.95,
    "stability_score_offset": 1.0,
    "box_nms_thresh": 0.7,
    "min_region_area": 0.004,     # fraction of the frame; smaller regions/holes are cleaned up
    "reseed_every": 20,           # frames between automatic re-seeding (new objects); 0 = first frame only
    "merge_iou": 0.5,             # a re-seeded mask with IoU above this with a tracked one keeps its id
    # model files; "" = not configured (never downloaded)
    "sam2_checkpoint": "",
    "sam2_config": "",
    "onnx_encoder": "",
    "onnx_decoder": "",
    # classical backend (see lib/dshgs/masks/classical.py)
    "classical_region_size": 14,
    "classical_target_regions": 24,
    "classical_max_cost": 14.0,
    "classical_edge_weight": 60.0,
    "classical_temporal_weight": 8.0,
}


def run(ctx) -> dict:
    p = ctx.params
    name, why = pick_backend(p)
    ctx.log.info("01_sam2: backend %s (%s)", name, why)
    frames = load_frames(ctx.frames)
    backend = get_backend(name, **backend_conf(name, p))
    res = backend.run(frames, progress=lambda it, total=None, desc=None: ctx.progress(it, total, desc),
                      log=ctx.log)
    for note in res.notes:
        ctx.log.info("01_sam2: %s", note)
    ids = res.ids
    if not res.instances:
        raise DshgsError(f"01_sam2: no instances found in any of the {len(frames)} frames (they are blank "
                         "or uniform); check the source video (source/frames/*.png)")
    blank = [t for t in range(len(frames)) if not ids[t].any()]
    if blank:
        ctx.log.warning("01_sam2: %d frame(s) without any instance (e.g. frame %d): blank frames?",
                        len(blank), blank[0])
    (ctx.out / "masks").mkdir(parents=True, exist_ok=True)
    for t in ctx.progress(range(len(frames)), total=len(frames), desc="write masks"):
        io.write_exr(ctx.out / "masks" / f"{t:05d}.exr", {"id": ids[t].astype(np.uint32)})
    io.write_json(ctx.out / "instances.json", {"backend": res.backend, "instances": res.instances})
    io.write_image(ctx.out / "contact_sheet.png", contact_sheet(frames, ids))
    per_frame = [len(np.unique(ids[t])) - (0 in ids[t]) for t in range(len(frames))]
    return {"backend": res.backend, "instances": len(res.instances), "frames": len(frames),
            "mean_instances_per_frame": float(np.mean(per_frame))}
