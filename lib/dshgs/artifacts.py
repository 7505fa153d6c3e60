"""Reading the stage artifacts: the one module a consumer imports to read what an upstream
stage wrote (the formats: docs/formats.md). No stage imports another area's internals; the
writers stay with their producers.

    frames(inputs["source"]), camera(inputs["source"])        00_source
    read_id_maps(inputs["01_sam2"])                            01: uint32 instance ids per frame
    read_pairs(inputs["02_roma"])                              02: the pair matches
    two_view_masks_dir(d03), focal_self_calibration(d03)       03
    final_masks_dir(d04, d03), read_points(d04), read_rigid(d04)  04
    stage_params(d, ClassifyConfig)                            any: the params it ran with
    describe_masks / describe_matches / describe_classify / describe_rigid   the report's tolerant views

Readers of files a stage needs raise a one-line DshgsError naming the file and the stage to
re-run; `describe_*` never raise (a damaged artifact still gets a report).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from . import io
from .errors import DshgsError

PARAMS_FILE = "params.json"  # every stage artifact: the params the stage resolved (write_params)
C = TypeVar("C")


# -- any stage: the params it resolved ------------------------------------------------------
def write_params(out: Path, cfg: Any) -> None:
    """`out`/params.json: the typed config a stage ran with (a dataclass), as JSON."""
    Path(out).mkdir(parents=True, exist_ok=True)
    io.write_json(Path(out) / PARAMS_FILE, io.json_safe(dataclasses.asdict(cfg)))


def stage_params(folder: Path, config_cls: type[C], stage: str) -> C:
    """The typed config the stage of artifact `folder` ran with (its params.json): what a
    later stage reads when it must agree with an upstream decision (04 judges 03's regions
    with 03's superpixels). Never the defaults: an artifact without the file is an error."""
    from .params import from_params

    f = Path(folder) / PARAMS_FILE
    if not f.is_file():
        raise DshgsError(f"{f} is missing: this {stage} artifact predates params.json; re-run {stage}")
    try:
        return from_params(config_cls, io.read_json(f))
    except (TypeError, DshgsError) as e:
        raise DshgsError(f"{f}: not {config_cls.__name__} params ({e}); re-run {stage}") from e


# -- 00_source -----------------------------------------------------------------------------------
def frames(source_dir: Path) -> list[Path]:
    """The ingested frames (RGB 8-bit PNG), in order."""
    return sorted((Path(source_dir) / "frames").glob("*.png"))


def camera(source_dir: Path) -> dict:
    """The source's camera.json: width, height, fps, K [3,3] with K_source ("source" when
    known, else a guess), world_to_camera [T][4][4] or None."""
    return io.read_json(Path(source_dir) / "camera.json")


def known_K(cam: dict) -> tuple[np.ndarray | None, bool]:
    """(K float64 [3,3] or None, whether the source gave it rather than a guess)."""
    K = cam.get("K")
    return (None if K is None else np.asarray(K, np.float64)), (cam.get("K_source") == "source" and K is not None)


# -- 01_sam2 -----------------------------------------------------------------------------------
def read_id_maps(folder: Path) -> list[np.ndarray]:
    """01_sam2's masks/*.exr -> list of uint32 [h,w] id maps (0 = no instance), in frame order."""
    paths = _listed(folder, "masks", "*.exr", "01_sam2")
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


def instance_sources(folder: Path) -> dict[int, str]:
    """{instance id: the cue that formed it} from 01's instances.json (its "source": isnet,
    classical, sam2, ...; an instance without one takes the backend's name); never raises."""
    d = io.read_json_record(Path(folder) / "instances.json") or {}
    backend = _text(d, "backend") or "unknown"
    rows = d.get("instances") if isinstance(d.get("instances"), list) else []
    return {int(r["id"]): str(r.get("source") or backend) for r in rows
            if isinstance(r, dict) and isinstance(r.get("id"), int)}


def describe_masks(folder: Path) -> dict:
    """{"backend", "instances" (count), "contact_sheet" (path or None)}; never raises."""
    d = io.read_json_record(Path(folder) / "instances.json") or {}
    inst = d.get("instances")
    return {"backend": _text(d, "backend"), "instances": len(inst) if isinstance(inst, list) else None,
            "contact_sheet": _file(folder, "contact_sheet.png")}


# -- 02_roma -----------------------------------------------------------------------------------
def check_pair_arrays(z: dict, path: Path, need_certainty: bool = True) -> tuple[int, int]:
    """(i, j) of a pair NPZ's arrays after checking them against the format: ptsA/ptsB real
    [N,2] and finite, certainty [N] finite, i < j integer scalars. DshgsError naming the
    file otherwise (a wrong array would fail deep in stage 03)."""
    missing = {"ptsA", "ptsB", "i", "j"} | ({"certainty"} if need_certainty else set())
    missing -= set(z)
    if missing:
        raise DshgsError(f"{path} lacks {sorted(missing)}: not a stage-02 pair file; re-run 02_roma")
    a, b, c = z["ptsA"], z["ptsB"], z.get("certainty")
    ok = all(x.ndim == 2 and x.shape[1] == 2 and x.dtype.kind in "fiu" for x in (a, b)) and a.shape == b.shape
    ok = ok and (c is None or (c.shape == (len(a),) and c.dtype.kind in "fiu"))
    ij = [z[k] for k in ("i", "j")]
    ok = ok and all(x.ndim == 0 and x.dtype.kind in "iu" for x in ij) and 0 <= int(ij[0]) < int(ij[1])
    if not ok:
        raise DshgsError(f"{path}: arrays do not follow the pair format (ptsA/ptsB [N,2], certainty [N], "
                         "integers 0 <= i < j); re-run 02_roma")
    if not all(np.all(np.isfinite(x)) for x in (a, b, *([] if c is None else [c]))):
        raise DshgsError(f"{path}: matches hold NaN/Inf; re-run 02_roma")
    return int(ij[0]), int(ij[1])


def read_pairs(folder: Path) -> list[dict]:
    """02_roma's pairs/*.npz -> [{"i", "j", "ptsA" [N,2], "ptsB" [N,2], "certainty" [N]}]."""
    pairs = []
    for p in _listed(folder, "pairs", "*.npz", "02_roma"):
        z = io.read_npz(p)
        i, j = check_pair_arrays(z, p, need_certainty=False)
        pairs.append({"i": i, "j": j, "ptsA": z["ptsA"], "ptsB": z["ptsB"], "certainty": z.get("certainty")})
    return pairs


def describe_matches(folder: Path) -> dict:
    """{"backend", "pairs" (count), "delta", "stride", "picture" (matches.png or None)}; never raises."""
    d = io.read_json_record(Path(folder) / "pairs.json") or {}
    pairs = d.get("pairs")
    return {"backend": _text(d, "backend"), "pairs": len(pairs) if isinstance(pairs, list) else 0,
            "delta": d.get("delta"), "stride": d.get("stride"), "picture": _file(folder, "matches.png")}


# -- 03_classify -----------------------------------------------------------------------------
def two_view_masks_dir(folder: Path | None) -> Path | None:
    """03's masks/ (0/255 PNG per frame: the two-view dynamic masks), None without an artifact."""
    return None if folder is None else Path(folder) / "masks"


def focal_self_calibration(folder: Path | None) -> float | None:
    """03's self-calibrated focal (px) for a source without intrinsics, else None."""
    f = None if folder is None else Path(folder) / "scores.json"
    if f is None or not f.is_file():
        return None
    calib = io.read_json(f).get("focal_self_calibration") or {}
    return calib.get("focal") or None


def describe_classify(folder: Path) -> dict:
    """{"criterion", "params" (scores.json's), "instances" (rows with a dict each), "notes",
    "pair_models" (one model name per pair), "picture" (densities.png or None)}; never raises."""
    scores = io.read_json_record(Path(folder) / "scores.json") or {}
    pairs = io.read_json_record(Path(folder) / "pairs.json") or {}
    rows = pairs.get("pairs") if isinstance(pairs.get("pairs"), list) else []
    inst = scores.get("instances") if isinstance(scores.get("instances"), list) else []
    return {"criterion": _text(scores, "criterion"),
            "params": scores.get("params") if isinstance(scores.get("params"), dict) else {},
            "instances": [x for x in inst if isinstance(x, dict)],
            "notes": [n for n in scores.get("notes") or [] if isinstance(n, str)],
            "pair_models": [str(q.get("model")) for q in rows if isinstance(q, dict) and q.get("model") is not None],
            "picture": _file(folder, "densities.png")}


# -- 04_sfm ------------------------------------------------------------------------------------
def final_masks_dir(sfm_dir: Path, classify_dir: Path | None = None) -> Path | None:
    """The dynamic masks both trainers and the export use: 04_sfm's masks/ (03's verified
    against the poses: the final ones), else 03_classify's for a 04 artifact that has none;
    None when neither exists (nothing moves)."""
    for folder in (Path(sfm_dir) / "masks", Path(classify_dir) / "masks" if classify_dir else None):
        if folder is not None and folder.is_dir():
            return folder
    return None


def read_points(sparse_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """xyz [M,3] float64 (world units) and rgb [M,3] uint8 of a COLMAP sparse model's finite
    points, in point-id order (a fixed order: a Gaussian init must not depend on a dict's)."""
    return io.colmap_points(io.read_colmap(sparse_dir))


RIGID_FORMAT = 1  # rigid.json's "format" this reader knows


def read_rigid(sfm_dir: Path) -> dict:
    """04's rigid.json (docs/formats.md, 04_sfm rigid.json): the JSON object, with each rigid
    object's `object_to_world` as F entries of a [4,4] float64 array or None and its `points`
    as a [M,3] float64 array (object coordinates, model-frame units); other objects keep
    None there. Poses and points are in the model frame, not normalised."""
    f = Path(sfm_dir) / "rigid.json"
    if not f.is_file():
        raise DshgsError(f"{f} is missing: this 04_sfm artifact predates the rigidity fit; re-run 04_sfm")
    d = io.read_json(f)
    if not isinstance(d, dict) or d.get("format") != RIGID_FORMAT or not isinstance(d.get("objects"), list):
        raise DshgsError(f"{f}: not a rigid.json of format {RIGID_FORMAT} (an 'objects' list); re-run 04_sfm")
    n = int(d["n_frames"])
    for o in d["objects"]:
        P = o.get("object_to_world")
        if P is not None:
            if len(P) != n:
                raise DshgsError(f"{f}: object {o.get('object_id')} has {len(P)} poses for {n} frames; "
                                 "re-run 04_sfm")
            o["object_to_world"] = [None if T is None else np.asarray(T, np.float64).reshape(4, 4) for T in P]
        if o.get("points") is not None:
            o["points"] = np.asarray(o["points"], np.float64).reshape(-1, 3)
    return d


def describe_rigid(sfm_dir: Path) -> list[dict]:
    """[{object_id, verdict, model, ratio, frames (count), why}] of 04's rigid.json, [] when
    it is missing or unreadable; never raises."""
    d = io.read_json_record(Path(sfm_dir) / "rigid.json") or {}
    rows = d.get("objects") if isinstance(d.get("objects"), list) else []
    return [{"object_id": o.get("object_id"), "verdict": _text(o, "verdict"), "model": _text(o, "model"),
             "ratio": o.get("ratio"), "frames": len(o.get("frames") or []), "why": _text(o, "why")}
            for o in rows if isinstance(o, dict)]


def _text(d: dict, key: str) -> str | None:
    return d.get(key) if isinstance(d.get(key), str) else None


def _file(folder: Path, name: str) -> Path | None:
    f = Path(folder) / name
    return f if f.is_file() else None


def _listed(folder: Path, sub: str, pattern: str, stage: str) -> list[Path]:
    """The files of `folder`/sub matching `pattern`, sorted; none is an error naming the stage."""
    paths = sorted((Path(folder) / sub).glob(pattern))
    if not paths:
        raise DshgsError(f"{folder}/{sub} has no {pattern}" + (" id maps" if sub == "masks" else "")
                         + f"; re-run stage {stage}")
    return paths
