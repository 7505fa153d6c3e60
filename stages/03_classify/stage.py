"""Stage 03: which instances move (paper §3.1, Eq. 1): epipolar-consistent match density per
instance mask, decided once per instance, written as a dynamic mask per frame."""
from __future__ import annotations

from dshgs.classify.params import DEFAULTS
from dshgs.classify.params import check_params as _check

VERSION = 3
INPUTS = ["source", "01_sam2", "02_roma"]
OUTPUTS = ["masks/", "scores.json", "pairs.json", "densities.png"]
PARAMS = dict(DEFAULTS)  # every param and its default: see lib/dshgs/classify/params.py


def check_params(params: dict) -> None:
    """Ranges and choices (tau_density, tau_ratio in (0, 1), ...): DshgsError naming the param."""
    _check(params)


def run(ctx) -> dict:
    import numpy as np  # heavy imports here: every CLI command loads this module

    from dshgs import io
    from dshgs.classify import classify_sequence
    from dshgs.classify.artifacts import read_id_maps, read_pairs, write_result
    from dshgs.errors import DshgsError

    frames = ctx.frames
    cam = ctx.camera
    id_maps = read_id_maps(ctx.inputs["01_sam2"])
    if len(id_maps) != len(frames):
        raise DshgsError(f"01_sam2 has {len(id_maps)} masks but the source has {len(frames)} "
                         "frames; re-run 01_sam2 on this source")
    pairs = read_pairs(ctx.inputs["02_roma"])
    known = cam.get("K_source") == "source" and cam.get("K") is not None
    K = np.asarray(cam["K"], np.float64) if cam.get("K") is not None else None

    def image(t: int) -> np.ndarray:
        return io.read_image(frames[t])

    res = classify_sequence(id_maps, pairs, K, K_known=known,
                            frame_size=(int(cam["width"]), int(cam["height"])), image=image,
                            params=ctx.params, log=ctx.log,
                            progress=lambda it, total=None, desc=None: ctx.progress(it, total, desc))
    for note in res.notes:
        ctx.log.info("03_classify: %s", note)
    return write_result(res, ctx.out, len(frames),
                        progress=lambda it, total=None, desc=None: ctx.progress(it, total, desc))
