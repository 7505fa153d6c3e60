"""Stage 06 from its inputs to its artifact folder (stages/06_dynamic/stage.py calls this)."""
from __future__ import annotations

import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from .. import artifacts, io
from ..gaussians4d.model import Gaussians4D
from ..gaussians4d.static_layer import StaticLayer, load_static
from dataclasses import asdict

from .config import DynamicConfig
from .train import DynamicResult, train_dynamic
from ..train.cameras import refined_cameras_json
from .training_views import load_scene
from .outputs import empty_npz, npz_arrays, write_frames
from .rigid_init import initial_rigid, object_labels, poses_normalised, read_rigid
from ..gaussians4d.rigid import RigidLayer
from ..train.preview import Preview, preview_frames


def _same_norm(d: dict, norm) -> bool:
    return (np.allclose(np.asarray(d["center"], np.float64), norm.center, rtol=0, atol=1e-9)
            and abs(float(d["scale"]) - norm.scale) <= 1e-9 * norm.scale)


@contextmanager
def cpu_threads(n: int):
    """torch intra-op threads set to n inside the block (restored after); n is 06's `threads`
    (why 2, and when 1: config.py and the stage README). On a machine loaded past its cores
    extra threads mostly add synchronisation (measured: 8x slower per step with 2 threads at
    load 12 on 2 cores)."""
    old = torch.get_num_threads()
    torch.set_num_threads(max(1, n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def dynamic_parameters(model: Gaussians4D) -> dict:
    """Learned numbers of the dynamic layers: the 4D Gaussians', the rigid movers' (their
    Gaussians and one 6-dof pose per object and frame) and the sum."""
    four_d = model.parameter_bytes() // 4
    r = model.rigid.parameter_count() if model.rigid is not None else 0
    return {"four_d": int(four_d), "rigid": int(r), "total": int(four_d + r)}


def rigid_summary(rigid: RigidLayer | None, scene, init_seconds: float) -> dict:
    """metrics.json's rigid section: each mover's instance id, Gaussians and frames posed, and
    how far 06 moved its fitted track (the corrections' largest rotation and translation)."""
    if rigid is None:
        return {"objects": [], "gaussians": 0, "init_seconds": 0.0}
    P = rigid.pose_matrices()
    objects = []
    for k, oid in enumerate(rigid.object_ids):
        ok = rigid.present[k]
        R0, T0 = rigid.base_rot[k][ok], rigid.base_trans[k][ok]
        R, T = P[k][ok][:, :3, :3], P[k][ok][:, :3, 3]
        cos = (((R0.transpose(1, 2) @ R).diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
        objects.append({"object_id": int(oid), "gaussians": int((rigid.object == k).sum()),
                        "frames_posed": int(ok.sum()),
                        "pose_correction_max_deg": float(torch.rad2deg(torch.acos(cos)).max()) if len(cos) else 0.0,
                        "pose_correction_max_world": float((T - T0).norm(dim=-1).max() / scene.norm.scale)
                        if len(T) else 0.0})
    return {"objects": objects, "gaussians": len(rigid),
            "init_seconds": float(init_seconds)}


def _previewer(shown: Preview, scene, cfg: DynamicConfig):
    """The training loop's preview hook: render, background and foreground (RGBA) of a few
    frames at the training size, as outputs.py writes them at the end."""
    def write(model, i_static, info: dict) -> None:
        from .outputs import _u8, composite_frame, foreground_rgba

        K = scene.K.to(model.device)
        imgs = {"render": {}, "background": {}, "foreground": {}}
        for i in preview_frames(scene.n_frames, cfg.preview_frames):
            if not bool(scene.registered[i]):
                continue
            img, bg, c, a = composite_frame(model, scene, i, i_static, K, scene.width, scene.height, cfg.backend)
            name = f"{i:05d}"
            imgs["render"][name], imgs["background"][name] = _u8(img), _u8(bg)
            imgs["foreground"][name] = foreground_rgba(c, a)
        shown.write(imgs, info)
    return write


def run(inputs: dict[str, Path], out: Path, cfg: DynamicConfig, ctx) -> dict:
    """Stage 06 (the one contract, dshgs.stage): train (or skip, when nothing moves) and
    write every output; returns the counts. Inputs by role: the frames (source), the SfM
    artifact (04_sfm), the static model's artifact (05_static; hybrid mode), and the final
    dynamic masks (04's, else 03's; none: nothing moves; all4d trains without them and uses
    them only for the metrics inside/outside)."""
    return _run_dynamic(artifacts.frames(inputs["source"]), inputs["04_sfm"], inputs.get("05_static"),
                        artifacts.final_masks_dir(inputs["04_sfm"], inputs.get("03_classify")), out, cfg,
                        ctx.log, progress=ctx.progress if ctx.show_progress else None,
                        checkpoint=ctx.checkpoint, device=ctx.device, sam_dir=inputs.get("01_sam2"))


def _run_dynamic(frames: list[Path], sfm_dir: Path, static_dir: Path | None, mask_dir: Path | None,
                 out: Path, cfg: DynamicConfig, log, progress=None, checkpoint=None,
                 device: str = "cpu", sam_dir: Path | None = None) -> dict:
    """device: "cpu" or "cuda" (the runner's ctx.device; "auto" means cuda when available);
    sam_dir: 01_sam2's folder (the instance ids that say which pixels a rigid mover covers)."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    with cpu_threads(cfg.threads):
        return _run(frames, Path(sfm_dir), static_dir, mask_dir, Path(out), cfg, log, progress, checkpoint,
                    device, sam_dir)


def load_inputs(frames, mask_dir, sfm, static_dir, max_side: int, hybrid: bool, log):
    """(scene, frozen static layer or None): the frames, masks and cameras (05's refined ones
    when it wrote them) in the normalisation 05 trained with, and 05's model (hybrid)."""
    cams_json = refined_cameras_json(static_dir)
    scene = load_scene(frames, mask_dir, sfm, max_side, cameras_json=cams_json)
    if cams_json is not None:
        log.info("06_dynamic: cameras from %s (05's refined poses)", cams_json)
    static = None
    if hybrid:
        loaded = load_static(Path(static_dir), scene.norm)
        if loaded.normalization is not None and not _same_norm(loaded.normalization, scene.norm):
            log.info("06_dynamic: 05_static was trained with normalisation %s (not 04's); using it",
                     loaded.normalization)
            scene = load_scene(frames, mask_dir, sfm, max_side, loaded.normalization, cams_json)
        static = loaded.layer
        scene.background = loaded.background
        log.info("06_dynamic: frozen static layer of %d Gaussians from 05's %s", len(static),
                 loaded.source)
    return scene, static


def rigid_movers(scene, sfm: Path, sam_dir: Path | None, cfg: DynamicConfig, log) -> RigidLayer | None:
    """The rigid layer's first Gaussians and pose tracks from 04's rigid.json and 01's ids
    (rigid_init.py); sets scene.rigid_labels. None when nothing is rigid or the layer is off
    (it needs mode hybrid, composite alpha and 01's instance ids)."""
    if not (cfg.rigid and cfg.mode == "hybrid" and cfg.composite == "alpha"):
        return None
    objects = read_rigid(sfm)
    if not objects:
        return None
    if sam_dir is None:
        log.warning("06_dynamic: 04 found %d rigid movers but 01_sam2's ids are not an input; all 4D",
                    len(objects))
        return None
    P, present = poses_normalised(objects, scene)
    labels = object_labels(objects, artifacts.read_id_maps(Path(sam_dir)), scene, present)
    layer = initial_rigid(objects, labels, scene, P, present, cfg.init_points_per_frame,
                          cfg.init_pixels_per_point, cfg.init_opacity, cfg.sh_degree, cfg.rigid_time_degree,
                          cfg.seed)
    if len(layer) == 0:
        log.info("06_dynamic: the rigid movers of 04 cover no pixel of a posed frame; all 4D")
        return None
    scene.rigid_labels = torch.from_numpy(labels)
    for k, o in enumerate(objects):
        log.info("06_dynamic: rigid mover %d (01 instance %d, %s): %d px over %d frames, %d initial 3D Gaussians",
                 k, int(o["object_id"]), o.get("model"), int((labels == k + 1).sum()),
                 int((labels == k + 1).any((1, 2)).sum()), int((layer.object == k).sum()))
    return layer


def _run(frames, sfm, static_dir, mask_dir, out, cfg, log, progress, checkpoint, device, sam_dir=None) -> dict:
    hybrid = cfg.mode == "hybrid"
    t0 = time.perf_counter()
    scene, static = load_inputs(frames, mask_dir, sfm, static_dir, cfg.max_side, hybrid, log)
    t_rigid = time.perf_counter()
    rigid = rigid_movers(scene, sfm, sam_dir, cfg, log)
    t_rigid = time.perf_counter() - t_rigid
    dyn_px = int(scene.masks[scene.registered].sum()) if hybrid else scene.masks.numel()
    if hybrid and dyn_px < max(cfg.min_dynamic_pixels, 1):
        log.info("06_dynamic: no dynamic pixel in any registered frame (03 found nothing "
                 "moving): no 4D Gaussians, no training")
        model = Gaussians4D.empty(cfg.sh_degree, cfg.time_degree)
        result = DynamicResult(model, StaticLayer.empty(cfg.sh_degree), {},
                               {"initial": 0, "final": 0, "demoted": 0, "pruned_never_visible": 0,
                                "train_seconds": 0.0, "refinements": [], "skipped": True})
        npz = empty_npz(scene.n_frames, scene.norm, cfg.sh_degree, cfg.time_degree, cfg.mode)
    else:
        shown = Preview(out, "06_dynamic", cfg.preview_after_s, log)
        result = train_dynamic(scene, static, cfg, log, progress, checkpoint, device,
                               preview=_previewer(shown, scene, cfg), rigid=rigid)
        result.stats["skipped"] = False
        npz = npz_arrays(result.model, scene, cfg.mode)

    model, demoted = result.model, result.demoted
    static_full = static
    if static is not None and len(demoted):
        static_full = static.cat(demoted)
    io.write_npz(out / "dynamic.npz", npz)
    demoted.write_ply(out / "static_demoted.ply", scene.norm)
    torch.save({"model": model.state_dict(), "demoted": demoted.arrays(),
                "config": asdict(cfg), "normalization": scene.norm.to_json(),
                "n_frames": scene.n_frames,
                "rigid": model.rigid.state_dict() if model.rigid is not None else None}, out / "checkpoint.pt")
    metrics = write_frames(out, model, static_full, scene, frames, cfg.backend, progress, device,
                           result.stats.get("train_frames"))
    stats = result.stats
    metrics.update({
        "mode": cfg.mode, "composite": cfg.composite,
        "dynamic_gaussians": len(model), "initial_gaussians": stats.get("initial", 0),
        "demoted_gaussians": stats.get("demoted", 0),
        "significance_pruned": stats.get("significance_pruned", 0),
        "pruned_never_visible": stats.get("pruned_never_visible", 0),
        "static_gaussians": len(static_full) if static_full is not None else 0,
        "parameter_bytes": model.parameter_bytes(),
        "dynamic_parameters": dynamic_parameters(model),
        "rigid": rigid_summary(model.rigid, scene, t_rigid if rigid is not None else 0.0),
        "train_seconds": float(stats.get("train_seconds", 0.0)),
        "stage_seconds": time.perf_counter() - t0,
        "trained": not stats.get("skipped", False),
        "train_size": [scene.width, scene.height],
        "gaussian_budget": stats.get("budget"),
        "gaussian_budget_ceiling": stats.get("budget_ceiling"),
        "budget_trace": stats.get("budget_trace", []),
        "planned_steps": stats.get("planned_steps"),
        "refine_stop": stats.get("refine_stop"),
        "refinements": stats.get("refinements", []),
    })
    Preview(out, "06_dynamic", 0).remove()  # the final outputs replace the preview
    io.write_json(out / "metrics.json", metrics)
    io.write_json(out / "curves.json", result.curves)
    return {"dynamic_gaussians": len(model), "demoted_gaussians": int(stats.get("demoted", 0)),
            "static_gaussians": metrics["static_gaussians"],
            "psnr": round(metrics["psnr"], 3) if metrics["psnr"] is not None else None,
            "train_seconds": round(metrics["train_seconds"], 2),
            "parameter_bytes": metrics["parameter_bytes"]}
