"""`dshgs eval`: score an export folder against a ground-truth scene folder.

Export (`dshgs export`, README "Data layouts": export layout): masks/, background/, render/,
foreground/ (RGBA), cameras.json, summary.json. Ground truth: the scene layout
(frames/, masks/, background/, cameras.json; all but frames/ optional) or a DAVIS-like
folder (frames/*.jpg + masks/*.png). Export frame i is GT frame i in sorted (natural)
name order; GT masks/backgrounds are paired with GT frames by file stem. A prediction
whose size differs from the GT is resized to it (nearest for masks, area for images) and
the output's "notes" say so. A figure whose GT or prediction is absent is None (JSON null).

Aggregates are means over the frames that have both sides; PSNR is averaged per frame
(as in the 3DGS evaluation scripts), so one identical frame makes the mean +inf.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from .. import io
from ..errors import DshgsError
from ..io import list_images, read_mask
from .metrics import boundary_f, boundary_tolerance_px, jaccard, psnr, ssim, ssim_from_map, ssim_map
from .lpips import LpipsOnnx
from .pose import pose_errors

COUNT_KEYS = ("dynamic_objects", "static_gaussians", "dynamic_gaussians")


# --------------------------------------------------------------------------- files
def _read(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DshgsError(f"{path}: cannot be read as an image; replace or delete the file")
    return img


def _scale(img: np.ndarray) -> float:
    return 65535.0 if img.dtype == np.uint16 else (1.0 if img.dtype.kind == "f" else 255.0)


def read_image(path: Path) -> np.ndarray:
    """RGB float64 [H,W,3] in [0,1] (gray is repeated, alpha dropped)."""
    img = _read(path)
    s = _scale(img)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[:, :, :3]
    return img[:, :, ::-1].astype(np.float64) / s


def read_alpha(path: Path) -> np.ndarray | None:
    """Boolean [H,W] alpha > 0.5 of an RGBA image; None when it has no alpha channel."""
    img = _read(path)
    if img.ndim != 3 or img.shape[2] != 4:
        return None
    return img[:, :, 3] > _scale(img) / 2


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise DshgsError(f"{path}: not valid JSON ({err}); re-export or fix the file") from err


def _camera_poses(path: Path) -> list | None:
    """[(file stem or None, world_to_camera 4x4 or None)] of a cameras.json, None if absent."""
    if not path.is_file():
        return None
    data = _read_json(path)
    frames = data.get("frames") if isinstance(data, dict) else None
    if not isinstance(frames, list):
        raise DshgsError(f"{path}: expected a 'frames' list (scene layout cameras.json)")
    out = []
    for k, fr in enumerate(frames):
        if not isinstance(fr, dict) or "world_to_camera" not in fr:
            raise DshgsError(f"{path}: frames[{k}] has no 'world_to_camera' (use null for an unregistered frame)")
        w2c = fr["world_to_camera"]
        w2c = None if w2c is None else np.asarray(w2c, dtype=np.float64)
        if w2c is not None and w2c.shape != (4, 4):
            raise DshgsError(f"{path}: frames[{k}].world_to_camera must be 4x4, got shape {w2c.shape}")
        stem = Path(fr["file"]).stem if isinstance(fr.get("file"), str) else None
        out.append((stem, w2c))
    return out


def _pair_by_stem(frames: list[Path], files: list[Path]) -> list[Path | None]:
    """files aligned to frames: by stem when any stem matches, else by sorted index."""
    by_stem = {p.stem: p for p in files}
    if any(f.stem in by_stem for f in frames):
        return [by_stem.get(f.stem) for f in frames]
    return [files[i] if i < len(files) else None for i in range(len(frames))]


def _find_count(summary, key: str):
    """summary["counts"][key] if present, else the first int under `key` at any depth."""
    if isinstance(summary, dict):
        counts = summary.get("counts")
        if isinstance(counts, dict) and _is_count(counts.get(key)):
            return counts[key]
    stack = [summary]
    while stack:
        node = stack.pop(0)
        if isinstance(node, dict):
            if _is_count(node.get(key)):
                return node[key]
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)
    return None


def _is_count(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


# --------------------------------------------------------------------------- helpers
def _mean(values: list) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def _fit(pred: np.ndarray, gt_hw: tuple[int, int], is_mask: bool, what: str, notes: set) -> np.ndarray:
    """pred resized to the GT's [H,W] (nearest for masks, area for images), noted once."""
    if pred.shape[:2] == gt_hw:
        return pred
    notes.add(f"{what}: prediction {pred.shape[1]}x{pred.shape[0]} resized to the ground truth's "
              f"{gt_hw[1]}x{gt_hw[0]} ({'nearest' if is_mask else 'area'})")
    h, w = gt_hw
    if is_mask:
        return cv2.resize(pred.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
    return cv2.resize(pred, (w, h), interpolation=cv2.INTER_AREA)


def _gt_part(path: Path | None, frame_hw: tuple[int, int], reader):
    """A GT mask/background read with `reader`, checked against its frame's [H,W]."""
    if path is None:
        return None
    arr = reader(path)
    if arr.shape[:2] != frame_hw:
        raise DshgsError(f"{path}: {arr.shape[1]}x{arr.shape[0]} but its frame is {frame_hw[1]}x{frame_hw[0]}; "
                         "ground-truth masks and backgrounds must match the frames' size")
    return arr


# --------------------------------------------------------------------------- evaluate
def evaluate(run_dir: Path, gt_dir: Path, lpips_onnx: Path | None = None, progress: bool = False) -> dict:
    """Metrics of the export `run_dir` against the ground-truth scene `gt_dir`.

    Returns a dict (README "`dshgs eval` output"):
      masks:      J (mean IoU), F (mean DAVIS boundary F), precision / recall (pixels,
                  summed over the clip), frames, bound_px
      foreground: J, F, frames of the foreground layer's alpha > 0.5 against GT masks
      background: psnr, ssim, lpips (vs GT background, all pixels), psnr_static, ssim_static (GT
                  mask == 0 only), psnr_static_input, ssim_static_input (vs the GT frames on
                  GT static pixels: usable without a GT background, e.g. DAVIS), frames
      render:     psnr, ssim, lpips vs the GT frames, frames
                  (lpips only with `lpips_onnx`, an LPIPS ONNX export; see dshgs.eval.lpips)
      pose:       see `pose_errors` (per-frame lists moved to per_frame)
      counts:     dynamic_objects, static_gaussians, dynamic_gaussians from summary.json
      per_frame:  {"frame": GT stems, metric name: list with None where not evaluated}
      notes:      what was missing, resized or mismatched
    progress: show a tqdm bar over frames (stderr).
    Raises DshgsError when gt_dir or run_dir is missing or gt_dir has no frames.
    """
    run_dir, gt_dir = Path(run_dir), Path(gt_dir)
    if not gt_dir.is_dir():
        raise DshgsError(f"ground truth {gt_dir}: no such folder; pass a scene folder with frames/ (--gt)")
    gt_frames = list_images(gt_dir / "frames")
    if not gt_frames:
        raise DshgsError(f"ground truth {gt_dir}: no images in {gt_dir / 'frames'}; pass a scene folder "
                         "(frames/, masks/, background/, cameras.json) or a DAVIS-like frames/ + masks/")
    if not run_dir.is_dir():
        raise DshgsError(f"export {run_dir}: no such folder; run `dshgs export NAME --out DIR` first")

    n = len(gt_frames)
    notes: list[str] = []
    lpips = LpipsOnnx(lpips_onnx) if lpips_onnx is not None else None
    if lpips is None:
        notes.append("LPIPS not computed: no LPIPS ONNX model given (lpips figures are null)")
    resize_notes: set[str] = set()
    gt_masks = _pair_by_stem(gt_frames, list_images(gt_dir / "masks"))
    gt_bgs = _pair_by_stem(gt_frames, list_images(gt_dir / "background"))
    if not any(gt_masks):
        notes.append(f"no ground-truth masks in {gt_dir / 'masks'}: mask and static-pixel figures are null")
    if not any(gt_bgs):
        notes.append(f"no ground-truth background in {gt_dir / 'background'}: background psnr/ssim are null")

    def export_list(sub: str) -> list[Path | None]:
        files = list_images(run_dir / sub)
        if not files:
            notes.append(f"export has no {sub}/: its figures are null")
        elif len(files) != n:
            notes.append(f"export {sub}/ has {len(files)} frames, ground truth {n}: "
                         f"frames matched by sorted index, {min(len(files), n)} compared")
        return [files[i] if i < len(files) else None for i in range(n)]

    pr_masks, pr_bgs = export_list("masks"), export_list("background")
    pr_render, pr_fg = export_list("render"), export_list("foreground")

    pf: dict[str, list] = {k: [None] * n for k in (
        "J", "F", "mask_tp", "mask_fp", "mask_fn", "foreground_J", "foreground_F",
        "background_psnr", "background_ssim", "background_psnr_static", "background_ssim_static",
        "background_psnr_static_input", "background_ssim_static_input",
        "background_lpips", "render_psnr", "render_ssim", "render_lpips")}
    pf["frame"] = [p.stem for p in gt_frames]
    bound_px = None
    fg_without_alpha = False
    region_err = {r: 0.0 for r in RENDER_REGIONS}   # the render's squared error summed per region
    region_px = {r: 0 for r in RENDER_REGIONS}

    for i in tqdm(range(n), desc="eval", unit="frame", disable=not progress):
        frame = read_image(gt_frames[i])
        gmask = _gt_part(gt_masks[i], frame.shape[:2], read_mask)
        pm_b = gm_b = None

        if gmask is not None and pr_masks[i] is not None:
            pm = _fit(read_mask(pr_masks[i]), gmask.shape, True, "masks", resize_notes)
            pf["J"][i], pf["F"][i] = jaccard(pm, gmask), boundary_f(pm, gmask)
            pm_b, gm_b = pm > 0, gmask > 0
            pf["mask_tp"][i] = int(np.count_nonzero(pm_b & gm_b))
            pf["mask_fp"][i] = int(np.count_nonzero(pm_b & ~gm_b))
            pf["mask_fn"][i] = int(np.count_nonzero(~pm_b & gm_b))
            bound_px = boundary_tolerance_px(gmask.shape)
        if gmask is not None and pr_fg[i] is not None:
            alpha = read_alpha(pr_fg[i])
            if alpha is None:
                fg_without_alpha = True
            else:
                pa = _fit(alpha, gmask.shape, True, "foreground", resize_notes)
                pf["foreground_J"][i], pf["foreground_F"][i] = jaccard(pa, gmask), boundary_f(pa, gmask)
        if pr_bgs[i] is not None and (gt_bgs[i] is not None or gmask is not None):
            bg = read_image(pr_bgs[i])
            if gt_bgs[i] is not None:
                gbg = _gt_part(gt_bgs[i], frame.shape[:2], read_image)
                bg_fit = _fit(bg, gbg.shape[:2], False, "background", resize_notes)
                smap = ssim_map(bg_fit, gbg)
                pf["background_psnr"][i], pf["background_ssim"][i] = psnr(bg_fit, gbg), ssim_from_map(smap)
                if lpips is not None:
                    pf["background_lpips"][i] = lpips(bg_fit, gbg)
                if gmask is not None:
                    pf["background_psnr_static"][i] = psnr(bg_fit, gbg, ~gmask)
                    pf["background_ssim_static"][i] = ssim_from_map(smap, ~gmask)
            if gmask is not None:
                bg_fit = _fit(bg, frame.shape[:2], False, "background", resize_notes)
                pf["background_psnr_static_input"][i] = psnr(bg_fit, frame, ~gmask)
                pf["background_ssim_static_input"][i] = ssim(bg_fit, frame, ~gmask)
        if pr_render[i] is not None:
            rd = _fit(read_image(pr_render[i]), frame.shape[:2], False, "render", resize_notes)
            pf["render_psnr"][i], pf["render_ssim"][i] = psnr(rd, frame), ssim(rd, frame)
            if pm_b is not None:
                err = ((rd.astype(np.float64) - frame) ** 2).mean(axis=-1)
                for r, sel in _render_regions(pm_b, gm_b).items():
                    region_err[r] += float(err[sel].sum())
                    region_px[r] += int(np.count_nonzero(sel))
            if lpips is not None:
                pf["render_lpips"][i] = lpips(rd, frame)

    if fg_without_alpha:
        notes.append("export foreground/ images have no alpha channel: foreground figures are null")
    notes.extend(sorted(resize_notes))

    def count(key: str) -> int:
        return sum(v is not None for v in pf[key])

    result = {
        "run_dir": str(run_dir),
        "gt_dir": str(gt_dir),
        "masks": {"J": _mean(pf["J"]), "F": _mean(pf["F"]), **_pixel_precision_recall(pf),
                  "frames": count("J"), "bound_px": bound_px},
        "foreground": {"J": _mean(pf["foreground_J"]), "F": _mean(pf["foreground_F"]),
                       "frames": count("foreground_J")},
        "background": {
            "psnr": _mean(pf["background_psnr"]), "ssim": _mean(pf["background_ssim"]),
            "lpips": _mean(pf["background_lpips"]),
            "psnr_static": _mean(pf["background_psnr_static"]),
            "ssim_static": _mean(pf["background_ssim_static"]),
            "psnr_static_input": _mean(pf["background_psnr_static_input"]),
            "ssim_static_input": _mean(pf["background_ssim_static_input"]),
            "frames": count("background_psnr"),
        },
        "render": {"psnr": _mean(pf["render_psnr"]), "ssim": _mean(pf["render_ssim"]),
                   "lpips": _mean(pf["render_lpips"]), "frames": count("render_psnr"),
                   "regions": _region_summary(region_err, region_px)},
        "pose": _pose_section(run_dir, gt_dir, gt_frames, pf, notes),
        "counts": _counts_section(run_dir, notes),
        "per_frame": pf,
        "notes": notes,
    }
    return result


# Where the render's error lives: the pixels split by the ground-truth mask and the export's
# masks. A low render PSNR then says whether the movers were missed (`missed`: the static
# layer must explain them), fitted badly (`hit`: 06's own pixels), static pixels called
# dynamic (`extra`), or the static scene itself (`static`).
RENDER_REGIONS = ("hit", "missed", "extra", "static")
REGION_WHAT = {"hit": "GT dynamic, masked", "missed": "GT dynamic, not masked",
               "extra": "GT static, masked", "static": "GT static, not masked"}


def _render_regions(pred: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray]:
    return {"hit": pred & gt, "missed": ~pred & gt, "extra": pred & ~gt, "static": ~pred & ~gt}


def _region_summary(err: dict[str, float], px: dict[str, int]) -> dict | None:
    """Per region over the whole clip: its share of the pixels, its PSNR (10 log10(1/MSE),
    MSE over its pixels and channels) and its share of the render's summed squared error.
    None without a frame that has a render, a prediction mask and a GT mask."""
    n, total = sum(px.values()), sum(err.values())
    if n == 0:
        return None
    out = {}
    for r in RENDER_REGIONS:
        e, k = err[r], px[r]
        out[r] = {"pixels": k / n,
                  "psnr": None if k == 0 else (math.inf if e == 0 else 10.0 * math.log10(k / e)),
                  "error_share": e / total if total > 0 else 0.0}
    return out


def _pose_section(run_dir: Path, gt_dir: Path, gt_frames: list[Path], pf: dict, notes: list) -> dict:
    """pose_errors of the export's cameras.json against the GT's, frame i to GT frame i."""
    n = len(gt_frames)
    gt_cams = _camera_poses(gt_dir / "cameras.json")
    est_cams = _camera_poses(run_dir / "cameras.json")
    gt_poses, est_poses = [None] * n, [None] * n
    if gt_cams is None:
        notes.append(f"no ground-truth cameras ({gt_dir / 'cameras.json'}): pose figures are null")
    else:
        stems = {s: p for s, p in gt_cams if s is not None}
        if len(stems) == len(gt_cams) and all(f.stem in stems for f in gt_frames):
            gt_poses = [stems[f.stem] for f in gt_frames]
        else:
            gt_poses = [gt_cams[i][1] if i < len(gt_cams) else None for i in range(n)]
    if est_cams is None:
        notes.append("export has no cameras.json: pose figures are null")
    else:
        if len(est_cams) != n:
            notes.append(f"export cameras.json has {len(est_cams)} frames, ground truth {n}: matched by index")
        est_poses = [est_cams[i][1] if i < len(est_cams) else None for i in range(n)]
    pe = pose_errors(est_poses, gt_poses)
    pf["rot_err_deg"] = pe.pop("per_frame_rot_err_deg")
    pf["centre_err"] = pe.pop("per_frame_centre_err")
    reason = pe.pop("reason")
    if reason and gt_cams is not None and est_cams is not None:
        notes.append(f"pose: {reason}")
    return pe


def _counts_section(run_dir: Path, notes: list) -> dict:
    path = run_dir / "summary.json"
    if not path.is_file():
        notes.append("export has no summary.json: counts are null")
        return {k: None for k in COUNT_KEYS}
    summary = _read_json(path)
    counts = {k: _find_count(summary, k) for k in COUNT_KEYS}
    missing = [k for k, v in counts.items() if v is None]
    if missing:
        notes.append(f"{path} has no {', '.join(missing)}: null")
    return counts


# --------------------------------------------------------------------------- output
def _fmt(v, unit: str = "", digits: int = 4) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float) and math.isinf(v):
        return "inf" + unit
    if isinstance(v, float):
        return f"{v:.{digits}f}{unit}"
    return f"{v}{unit}"


def _pixel_precision_recall(pf: dict) -> dict:
    """Pixel precision and recall of the masks over the whole clip (sums of the per-frame
    counts): J says how far the masks are off, these say which way. Low precision: static
    pixels called dynamic (or what the ground truth leaves out: shadows, reflections, a
    second animal); low recall: movers missed. None without a compared frame."""
    tp, fp, fn = (sum(v for v in pf[k] if v is not None) for k in ("mask_tp", "mask_fp", "mask_fn"))
    has = any(v is not None for v in pf["mask_tp"])
    return {"precision": (tp / (tp + fp) if tp + fp else 0.0) if has else None,
            "recall": (tp / (tp + fn) if tp + fn else 1.0) if has else None}


def format_table(result: dict) -> str:
    """The headline figures of `evaluate`'s result as an aligned text table (n/a = null)."""
    m, fg, bg, rd, po, co = (result.get(k, {}) for k in ("masks", "foreground", "background", "render", "pose", "counts"))
    rows = [
        ("masks J", _fmt(m.get("J")), f"{m.get('frames', 0)} frames"),
        ("masks precision / recall", f"{_fmt(m.get('precision'))} / {_fmt(m.get('recall'))}", "pixels, whole clip"),
        ("masks F", _fmt(m.get("F")), f"tolerance {m.get('bound_px')} px" if m.get("bound_px") is not None else ""),
        ("foreground J (alpha>0.5)", _fmt(fg.get("J")), f"{fg.get('frames', 0)} frames"),
        ("background PSNR", _fmt(bg.get("psnr"), " dB", 2), f"{bg.get('frames', 0)} frames"),
        ("background SSIM", _fmt(bg.get("ssim")), ""),
        ("background LPIPS", _fmt(bg.get("lpips")), ""),
        ("background PSNR static", _fmt(bg.get("psnr_static"), " dB", 2), "GT mask == 0"),
        ("background SSIM static", _fmt(bg.get("ssim_static")), "GT mask == 0"),
        ("background PSNR static vs input", _fmt(bg.get("psnr_static_input"), " dB", 2), ""),
        ("render PSNR", _fmt(rd.get("psnr"), " dB", 2), f"{rd.get('frames', 0)} frames"),
        ("render SSIM", _fmt(rd.get("ssim")), ""),
        ("render LPIPS", _fmt(rd.get("lpips")), ""),
        *[(f"render PSNR {r}", _fmt(g.get("psnr"), " dB", 2),
           f"{100 * g['pixels']:.1f}% of pixels, {100 * g['error_share']:.1f}% of the error ({REGION_WHAT[r]})")
          for r, g in (rd.get("regions") or {}).items()],
        ("pose rotation error", _fmt(po.get("rot_err_deg"), " deg", 3),
         f"aligned by {po['rot_align']}" if po.get("rot_align") else ""),
        ("pose rotation error, Sim3 rotation", _fmt(po.get("rot_err_deg_sim3"), " deg", 3),
         f"Sim3 rotation 1-sigma {_fmt(po.get('sim3_rot_sigma_deg'), ' deg', 3)}"
         if po.get("sim3_rot_sigma_deg") is not None else ""),
        ("pose rotation error, by orientations", _fmt(po.get("rot_err_deg_orient"), " deg", 3), ""),
        ("pose ATE", _fmt(po.get("ate"), "", 5), "GT units, after Sim3"),
        ("pose ATE / trajectory length", _fmt(po.get("ate_rel"), "", 5), ""),
        ("pose registered", f"{po.get('registered', 0)}/{po.get('frames', 0)}", ""),
        ("dynamic objects", _fmt(co.get("dynamic_objects")), ""),
        ("static Gaussians", _fmt(co.get("static_gaussians")), ""),
        ("dynamic Gaussians", _fmt(co.get("dynamic_gaussians")), ""),
    ]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    lines = [f"{'metric':<{w0}}  {'value':>{w1}}", "-" * (w0 + w1 + 2)]
    lines += [f"{a:<{w0}}  {b:>{w1}}  {c}".rstrip() for a, b, c in rows]
    lines += [f"note: {s}" for s in result.get("notes", [])]
    return "\n".join(lines)


def to_jsonable(obj):
    """A copy of `obj` that strict JSON accepts: +-inf and nan become the strings "inf", "-inf", "nan"."""
    if isinstance(obj, dict):
        return {k: to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    return obj


def write_json(path: Path, result: dict) -> Path:
    """Write `result` as strict JSON (NaN/Inf as null: see `to_jsonable`), atomically; returns
    the path. Same argument order as io.write_json."""
    io.write_json(path, to_jsonable(result))
    return Path(path)


def eval_command(run_dir: Path, gt_dir: Path, json_path: Path | None = None,
                 lpips_onnx: Path | None = None) -> dict:
    """What `dshgs eval DIR --gt SCENE_DIR [--json FILE]` does: evaluate, print the table, write JSON."""
    result = evaluate(run_dir, gt_dir, lpips_onnx, progress=True)
    print(format_table(result))
    if json_path is not None:
        write_json(json_path, result)
    return result
