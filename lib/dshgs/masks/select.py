"""Which backend `auto` picks, and the per-backend config taken from the stage params."""
from __future__ import annotations

import importlib.util
from pathlib import Path

from ..errors import DshgsError


def sam2_available(params: dict) -> bool:
    """True when the official `sam2` package imports and a checkpoint is configured."""
    return bool(params.get("sam2_checkpoint")) and importlib.util.find_spec("sam2") is not None


def isnet_model(params: dict) -> tuple[Path, str | None]:
    """(ISNet model path, problem or None): params["isnet_model"] when set (used as it is), else
    the installed file, which must have the pinned sha256 (isnet_fetch.py)."""
    from .isnet_fetch import check_installed

    if params.get("isnet_model"):
        path = Path(params["isnet_model"]).expanduser()
        return path, None if path.is_file() else f"isnet_model {path} does not exist"
    return check_installed()


def pick_backend(params: dict) -> tuple[str, str]:
    """Return (backend name, why) for params["backend"] in auto|sam2|sam2-onnx|isnet|classical
    (auto takes isnet only with auto_isnet)."""
    b = params.get("backend", "auto")
    if b != "auto":
        return b, f"backend={b} was asked for"
    if sam2_available(params):
        return "sam2", "auto: the sam2 package imports and sam2_checkpoint is set"
    if params.get("onnx_encoder") and params.get("onnx_decoder"):
        return "sam2-onnx", "auto: onnx_encoder and onnx_decoder are set"
    if params.get("auto_isnet", False):  # the model's hash only when auto may take it
        path, isnet_problem = isnet_model(params)
        if isnet_problem is None:
            return "isnet", f"auto: the ISNet model {path} is there" + ("" if params.get("isnet_model") else
                                                                        " with the pinned sha256")
    else:
        isnet_problem = "auto_isnet is off (backend=isnet uses the ISNet model)"
    why = []
    if not params.get("sam2_checkpoint"):
        why.append("sam2_checkpoint is not set")
    elif importlib.util.find_spec("sam2") is None:
        why.append("the sam2 package is not installed (pip install -e '.[sam2]')")
    if not (params.get("onnx_encoder") and params.get("onnx_decoder")):
        why.append("onnx_encoder/onnx_decoder are not set")
    why.append(isnet_problem)
    return "classical", "auto: " + "; ".join(why) + " -> classical (no weights)"


def backend_conf(name: str, p: dict) -> dict:
    """The keyword config for get_backend(name, **conf) from the stage params."""
    amg = {k: p[k] for k in ("points_per_side", "points_per_batch", "crop_n_layers", "pred_iou_thresh",
                             "stability_score_thresh", "stability_score_offset", "box_nms_thresh",
                             "min_region_area") if k in p}
    track = {k: p[k] for k in ("reseed_every", "merge_iou") if k in p}
    if name in ("classical", "isnet"):
        conf = {k[len("classical_"):]: v for k, v in p.items() if k.startswith("classical_")}
        if "min_region_area" in p:
            conf["min_region_area"] = p["min_region_area"]
        if name == "classical":
            return conf
        path, problem = isnet_model(p)
        if problem is not None:
            raise DshgsError(f"01_sam2 backend isnet: {problem}, or use backend=classical")
        own = {k[len("isnet_"):]: p[k] for k in ("isnet_size", "isnet_every", "isnet_threshold") if k in p}
        return {"model": path, **own, **conf}
    if name == "sam2-onnx":
        for k in ("onnx_encoder", "onnx_decoder"):
            if not p.get(k):
                raise DshgsError(f"01_sam2.{k} is not set; give the path of the exported ONNX file "
                                 "(tools/export_sam2_onnx.py) or use backend=classical")
        return {"encoder": Path(p["onnx_encoder"]), "decoder": Path(p["onnx_decoder"]), **amg, **track}
    if name == "sam2":
        for k in ("sam2_checkpoint", "sam2_config"):
            if not p.get(k):
                raise DshgsError(f"01_sam2.{k} is not set; give a local SAM2 checkpoint path and its config "
                                 "name (e.g. configs/sam2.1/sam2.1_hiera_t.yaml), or use backend=classical")
        return {"checkpoint": Path(p["sam2_checkpoint"]), "config": p["sam2_config"], **amg, **track}
    raise DshgsError(f"01_sam2.backend: unknown backend {name!r}; use auto|sam2|sam2-onnx|isnet|classical")
