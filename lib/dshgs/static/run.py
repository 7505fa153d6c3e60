"""Stage 05 end to end: read the upstream artifacts, train, write every output.

    counts = run(inputs, out, cfg, ctx)   # inputs: source, 03_classify, 04_sfm; cfg: StaticConfig

Inputs by role: the source frames (RGB PNG paths, in order), the SfM artifact (04_sfm:
cameras.json, normalization.json, sparse/), the final dynamic masks (0/255; None or a
missing file = nothing moves). Outputs (docs/formats.md): checkpoint.pt, static.ply,
render/, alpha/, metrics.json, curves.json, curves.png, cameras.json.
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import asdict, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch

from .. import artifacts, io
from ..errors import DshgsError
from ..train.cameras import Cameras, Normalization, load_cameras, read_normalization
from ..train.inputs import as_float_image, dynamic_mask, load_frames, static_weights
from ..train.pose_opt import fit_pose, refined_renderer
from .outputs import frame_metrics, plot_curves, summarize, world_model
from ..train.holdout import split_holdout
from .config import StaticConfig
from .polish import polish, worst_trained
from ..train.preview import Preview, preview_frames
from .train import TrainData, eval_background, refined_viewmats, render_frames, train_static

def _normalization(sfm_dir: Path, cams_json: Path, n_frames: int, xyz: np.ndarray, log) -> Normalization:
    f = sfm_dir / "normalization.json"
    if f.is_file():
        return read_normalization(f)
    from ..geometry.normalization import scene_normalization
    from ..train.cameras import read_cameras_json

    _, _, _, poses = read_cameras_json(cams_json, n_frames)
    centers = np.array([np.linalg.inv(T)[:3, 3] for T in poses if T is not None])
    d = scene_normalization(centers, xyz)
    if log:
        log.info(f"05_static: {f} missing; normalising with centre {d['center']} scale {d['scale']:.4g} "
                 "computed from the cameras and points")
    return Normalization(np.asarray(d["center"], np.float64), float(d["scale"]))


@contextmanager
def frozen(model):
    """The model's parameters without gradients inside the block (restored after). A camera
    fitted to the model optimises 6 pose numbers; with the parameters tracking gradients each
    fit step also back-propagated into every Gaussian, a cost that grew with the model (5.6 s
    a camera at 99k Gaussians)."""
    flags = {k: v.requires_grad for k, v in model.params.items()}
    model.requires_grad_(False)
    try:
        yield model
    finally:
        for k, v in model.params.items():
            v.requires_grad_(flags[k])


def refine_cameras(model, res, data: TrainData, cams: Cameras, posed: Cameras, frames: list[Path],
                   mask_dir: Path | None, cfg: StaticConfig, log) -> tuple[Cameras, Cameras, dict]:
    """The cameras every output uses: the training cameras with the deltas learned beside the
    Gaussians (pose_opt), and every camera not trained on (held out; 04's interpolated poses)
    fitted to the frozen model on its static pixels. Returns (cams, posed, report): the
    trainable cameras, all posed cameras, and per frame how its pose was refined and by how much."""
    report = {"enabled": bool(cfg.pose_opt), "frames": {}}
    if not cfg.pose_opt or res.poses is None:
        return cams, posed, report
    vm = res.poses.refined(data.cams.viewmats.to(res.poses.xi.device)).cpu()
    trained = {cams.frame_ids[k]: k for k in data.train}  # frame id -> its position in cams
    new = posed.viewmats.clone()
    where = {i: k for k, i in enumerate(posed.frame_ids)}
    for i, k in trained.items():
        new[where[i]] = vm[k]
    fit = [i for i in posed.frame_ids if i not in trained]
    # at the training size: at half of it a small frame's fit is aliasing-limited (the held-out
    # PSNR of a 128x72 synthetic clip fell from 27 to 23 dB)
    W, H = data.cams.width, data.cams.height
    dev = model.means.device
    if fit and cfg.pose_fit_steps > 0:
        small = posed.at_size(W, H)
        imgs = load_frames(frames, fit, W, H)
        wts, _ = static_weights(mask_dir, fit, (posed.full_width, posed.full_height), W, H, cfg.mask_dilate_px)
        bg = eval_background(cfg.background).to(dev)
        t0 = time.perf_counter()
        with frozen(model):
            for j, i in enumerate(fit):
                K = small.Ks[where[i]:where[i] + 1].to(dev)
                V0 = posed.viewmats[where[i]].to(dev)
                render = refined_renderer(model, V0, K, W, H, cfg.sh_degree, bg[None])
                V, before, after = fit_pose(render, V0, as_float_image(imgs[j]).to(dev), wts[j].float().to(dev),
                                            cfg.pose_fit_steps, cfg.pose_fit_lr)
                new[where[i]] = V.detach().cpu()
                report["frames"][i] = {"how": "fitted", "l1_before": round(before, 5), "l1_after": round(after, 5)}
        if log:
            log.info(f"05_static: fitted {len(fit)} cameras not trained on (held out / interpolated) to the "
                     f"model, {cfg.pose_fit_steps} steps each, in {time.perf_counter() - t0:.1f} s")
    for k, i in enumerate(posed.frame_ids):
        D = new[k].double() @ torch.linalg.inv(posed.viewmats[k].double())
        rot = float(torch.rad2deg(torch.arccos(((torch.trace(D[:3, :3]) - 1) / 2).clamp(-1, 1))))
        entry = report["frames"].setdefault(i, {"how": "trained"})
        entry.update(rotation_deg=round(rot, 5), translation=round(float(D[:3, 3].norm()), 6))
    rots = [f["rotation_deg"] for f in report["frames"].values()]
    trans = [f["translation"] for f in report["frames"].values()]
    report["median_rotation_deg"], report["max_rotation_deg"] = float(np.median(rots)), float(np.max(rots))
    report["median_translation"], report["max_translation"] = float(np.median(trans)), float(np.max(trans))
    report["units"] = "translation in normalised scene units (04's normalization.json)"
    if log:
        log.info(f"05_static: refined cameras: rotation median {report['median_rotation_deg']:.3f} deg "
                 f"(max {report['max_rotation_deg']:.3f}), translation median {report['median_translation']:.4f} "
                 f"(max {report['max_translation']:.4f}) scene units")
    posed = replace(posed, viewmats=new)
    keep = [where[i] for i in cams.frame_ids]
    return replace(cams, viewmats=new[keep]), posed, report


def write_refined_cameras(src: Path, dest: Path, posed: Cameras, norm: Normalization, report: dict) -> None:
    """04's cameras.json with the refined poses (world units) in place of 04's, and per frame
    "pose_refined" ("trained" with the Gaussians, "fitted" to the model afterwards); 04's own
    pose stays beside it as "sfm_world_to_camera". Without pose_opt, 04's file as it is."""
    d = io.read_json(src)
    if report.get("enabled"):
        for k, i in enumerate(posed.frame_ids):
            f = d["frames"][i]
            f["sfm_world_to_camera"] = f.get("world_to_camera")
            T = norm.camera_to_world_units(posed.viewmats[k].double().numpy())
            U, _, Vt = np.linalg.svd(T[:3, :3])  # the float32 training pose made a rotation again
            T[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
            f["world_to_camera"] = T.tolist()
            f["pose_refined"] = report["frames"][i]["how"]
    io.write_json(dest, d)


def train_size(width: int, height: int, render_scale: float) -> tuple[int, int]:
    """Training resolution: the frames' size times render_scale (at least 16 px a side)."""
    if not 0 < render_scale <= 1:
        raise DshgsError(f"05_static.render_scale={render_scale}: use a value in (0, 1]")
    return max(16, int(round(width * render_scale))), max(16, int(round(height * render_scale)))


def _previewer(shown: Preview, data: TrainData, cfg: StaticConfig) -> Callable:
    """The training loop's preview hook: renders of a few frames at the training size, from
    the cameras as they are refined so far."""
    def write(model, poses, info: dict) -> None:
        bg = eval_background(cfg.background).to(model.means.device)
        cams = replace(data.cams, viewmats=refined_viewmats(data, poses, "cpu"))
        picks = preview_frames(len(cams.frame_ids), cfg.preview_frames)
        imgs, _ = render_frames(model, cams, picks, cfg.sh_degree, bg)
        shown.write({"render": {f"{cams.frame_ids[k]:05d}": imgs[j].numpy() for j, k in enumerate(picks)}}, info)
    return write


def run(inputs: dict[str, Path], out: Path, cfg: StaticConfig, ctx) -> dict:
    """Stage 05 (the one contract, dshgs.stage): inputs source, 04_sfm and 03_classify (whose
    masks stand in for a 04 artifact without masks/); trains and writes the artifact."""
    return _run_static(artifacts.frames(inputs["source"]), inputs["04_sfm"],
                       artifacts.final_masks_dir(inputs["04_sfm"], inputs.get("03_classify")), out, cfg,
                       checkpoint=ctx.checkpoint, progress=ctx.progress, log=ctx.log, device=ctx.device)


def _run_static(frames: list[Path], sfm_dir: Path, mask_dir: Path | None, out: Path,
                cfg: StaticConfig, checkpoint=None, progress: Callable | None = None,
                log=None, device: str = "cpu") -> dict:
    """Train the static model and write the outputs into `out`; return the manifest counts."""
    t0 = time.perf_counter()
    sfm_dir, out = Path(sfm_dir), Path(out)
    n = len(frames)
    if n == 0:
        raise DshgsError("05_static: the source has no frames; re-run the source step")
    cams_json = sfm_dir / "cameras.json"
    xyz, rgb = artifacts.read_points(sfm_dir / "sparse")
    norm = _normalization(sfm_dir, cams_json, n, xyz, log)
    posed = load_cameras(cams_json, norm, n, interpolated=True)  # interpolated poses: rendered, not trained on
    cams = posed.trainable()
    first = io.read_image(frames[cams.frame_ids[0]])
    if first.shape[:2] != (cams.full_height, cams.full_width):
        raise DshgsError(f"{cams_json} is for {cams.full_width}x{cams.full_height} frames but "
                         f"{frames[cams.frame_ids[0]]} is {first.shape[1]}x{first.shape[0]}; "
                         "re-run 04_sfm on this source")
    guessed = posed.guessed
    unregistered = [i for i in range(n) if i not in set(posed.frame_ids)]
    if guessed and log:
        log.info(f"05_static: {len(guessed)} of {n} frames have an interpolated pose (04's pose_source): "
                 f"rendered, not trained on: {guessed[:10]}{' ...' if len(guessed) > 10 else ''}")
    if unregistered and log:
        log.info(f"05_static: {len(unregistered)} of {n} frames have no camera and get no render: "
                 f"{unregistered[:10]}{' ...' if len(unregistered) > 10 else ''}")
    if mask_dir is not None and not Path(mask_dir).is_dir():
        mask_dir = None
    if mask_dir is None and log:
        log.info("05_static: no dynamic masks; every pixel is supervised")

    Wt, Ht = train_size(cams.full_width, cams.full_height, cfg.render_scale)
    tcams = cams.at_size(Wt, Ht)
    full = (cams.full_width, cams.full_height)
    images = load_frames(frames, cams.frame_ids, Wt, Ht)
    weights, dyn_frac = static_weights(mask_dir, cams.frame_ids, full, Wt, Ht, cfg.mask_dilate_px)
    train, hold = split_holdout(cams.frame_ids, cfg.holdout_every)
    data = TrainData(images, weights.bool(), tcams, train, hold)
    if log:
        log.info(f"05_static: {len(xyz)} SfM points, {len(train)} training and {len(hold)} held-out "
                 f"frames at {Wt}x{Ht}, mean dynamic fraction {np.mean(dyn_frac):.3f}")

    shown = Preview(out, "05_static", cfg.preview_after_s, log)
    res = train_static(data, norm.apply(xyz), rgb, cfg, checkpoint=checkpoint, progress=progress,
                       log=log, device=device, preview=_previewer(shown, data, cfg))
    model = res.model
    cams, posed, pose_report = refine_cameras(model, res, data, cams, posed, frames, mask_dir, cfg, log)
    tcams = cams.at_size(Wt, Ht)
    data = replace(data, cams=tcams)
    bg = eval_background(cfg.background)

    split_of = {k: "holdout" for k in hold}
    kernel = None
    if cfg.mask_dilate_px > 0:
        r = cfg.mask_dilate_px
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))

    def render_and_score(c, k: int, write: bool = True) -> tuple[dict, torch.Tensor]:
        """Frame c.frame_ids[k]'s metrics over the static pixels (outside the dilated dynamic
        mask) at the frame size, and its render; `write`: its render and alpha written too."""
        i = c.frame_ids[k]
        img, alpha = render_frames(model, c, [k], cfg.sh_degree, bg)
        if write:
            io.write_image(out / "render" / f"{i:05d}.png", img[0].numpy())
            io.write_image(out / "alpha" / f"{i:05d}.png", alpha[0].numpy())
        frame = io.read_image(frames[i]).astype(np.float32) / 255.0
        dyn = dynamic_mask(mask_dir, i, full).astype(np.uint8)
        if kernel is not None and dyn.any():
            dyn = cv2.dilate(dyn, kernel)
        return {"frame": i, **frame_metrics(img[0].numpy(), frame, dyn == 0)}, img

    def scored(k: int, write: bool = True) -> dict:
        """render_and_score of training camera k, with its metrics at the training size."""
        row, img = render_and_score(cams, k, write)
        small, _ = render_frames(model, tcams, [k], cfg.sh_degree, bg) if (Wt, Ht) != full else (img, None)
        ms = frame_metrics(small[0].numpy(), data.image(k).numpy(), data.weight(k).numpy() > 0)
        return {**row, "split": split_of.get(k, "train"), "psnr_train_size": ms["psnr"],
                "ssim_train_size": ms["ssim"]}

    # the held-out frames measured first (generalisation), then trained on (the delivered render)
    held_before, polish_report = None, None
    worst = worst_trained(model, data, cfg)
    if (hold or worst) and cfg.polish_steps > 0:
        held_before = [scored(k, write=False) for k in hold] if hold else None
        polish_report = polish(model, data, hold, cfg, log=log, progress=progress, worst=worst)

    with io.atomic_write(out / "checkpoint.pt") as tmp:
        torch.save({"model": model.state(), "normalization": norm.to_json(), "frame": "normalised",
                    "step": res.steps, "config": asdict(cfg), "frame_ids": list(cams.frame_ids)}, tmp)
    from ..gaussians.ply import save_ply

    save_ply(out / "static.ply", world_model(model, norm))

    it = range(len(cams.frame_ids))
    per_frame = [scored(k) for k in (progress(it, total=len(it), desc="05_static renders") if progress else it)]
    for i in guessed:  # rendered from the interpolated pose; scored at the frame size only
        row, _ = render_and_score(posed, posed.frame_ids.index(i))
        per_frame.append({**row, "split": "interpolated", "psnr_train_size": None, "ssim_train_size": None})
    per_frame.sort(key=lambda f: f["frame"])

    def block(split: str, rows: list | None = None) -> dict:
        fr = [f for f in (per_frame if rows is None else rows) if f["split"] == split]
        return {"frames": len(fr), "psnr": summarize(fr, "psnr"), "ssim": summarize(fr, "ssim"),
                "psnr_train_size": summarize(fr, "psnr_train_size"),
                "ssim_train_size": summarize(fr, "ssim_train_size")}

    holdout = block("holdout")
    after = {f["frame"]: f["psnr_train_size"] for f in per_frame}
    for w in (polish_report or {}).get("worst_trained", []):
        w["psnr_after"] = after.get(w["frame"])
    if held_before is not None:  # the model's held-out numbers are those from before the polish
        polish_report["holdout_after"] = holdout
        holdout = {**block("holdout", held_before), "measured": "before the polish"}
    metrics = {
        "train": block("train"), "holdout": holdout, "interpolated": block("interpolated"),
        "gaussians": len(model),
        "steps": res.steps, "planned_steps": res.planned_steps, "stopped_early_at": res.stopped_early,
        "growth_ended_at": res.growth_ended, "significance_pruned": res.significance_pruned,
        "training_views": res.views,
        "densify_every": res.densify_every, "relocated": res.relocated,
        "resumed_from": res.resumed_from,
        "train_wall_seconds": round(res.wall_seconds, 2), "ms_per_step": res.ms_per_step,
        "wall_seconds": round(time.perf_counter() - t0, 2),
        "frame_size": [cams.full_width, cams.full_height], "train_size": [Wt, Ht],
        "registered": len(cams.frame_ids), "interpolated_poses": guessed, "unregistered": unregistered,
        "sfm_points": int(len(xyz)), "normalization": norm.to_json(),
        "mean_dynamic_fraction": round(float(np.mean(dyn_frac)), 5),
        "config": asdict(cfg), "frames": per_frame,
    }
    metrics["pose_refinement"] = pose_report
    metrics["polish"] = polish_report or {"steps_per_frame": cfg.polish_steps, "frames": 0, "steps": 0}
    shown.remove()  # the final outputs are written: the preview goes
    io.write_json(out / "metrics.json", metrics)
    write_refined_cameras(cams_json, out / "cameras.json", posed, norm, pose_report)
    io.write_json(out / "curves.json", res.curves)
    plot_curves(out / "curves.png", res.curves)
    head = metrics["holdout"] if hold else metrics["train"]
    return {"static_gaussians": len(model), "psnr": head["psnr"], "ssim": head["ssim"],
            "train_psnr": metrics["train"]["psnr"], "renders": len(per_frame),
            "unregistered": len(unregistered), "steps": res.steps}
