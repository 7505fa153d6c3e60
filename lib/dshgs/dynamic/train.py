"""Stage 06 training: 4D Gaussians for what moves, over a frozen static layer (paper §3.2-3.3).

hybrid (default): the static model of stage 05 is frozen (no gradients) and rendered
once per frame (I_static); the 4D Gaussians start under the dynamic masks only, and the
image is the paper's Eq. 7, I = C_dyn + (1 - A_dyn) I_static (composite="alpha"), or one
depth-sorted rasterization of static and dynamic Gaussians together (composite="joint").
Loss: (1 - lambda) L1 + lambda D-SSIM on the full frame, plus the background loss
    L_bg = mean over pixels outside the dynamic masks of -log(1 - min(A_dyn, bg_alpha_max)),
weighted by bg_weight, so the dynamic layer stays empty where nothing moves. Densify/prune
on the sliced 2D gradients (densify.py), under the cap of budget.py (fixed by default; with
budget_growth > 1 it grows when the movers' error stalls at it), which also plans the steps
per training frame; prune Gaussians never visible at any frame; at
`demote_at` of the schedule, demote time-invariant 4D Gaussians to the static layer
(demote.py) and go on training against the updated I_static. An optional retraining pass
(§3.2) trains `retrain_iters` more steps, without densification, with the background
loss weight multiplied by `retrain_bg_scale`.

all4d (baseline, plain 4DGS): no static model, every pixel dynamic, 4D Gaussians from the
SfM points at random times, black behind them, no background loss, no demotion.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import partial

import numpy as np
import torch
from torch import Tensor

from ..errors import DshgsError
from ..gaussians4d.demote import DemoteConfig, time_invariant, to_static
from ..gaussians.ops import remove
from ..gaussians.strategy import NEVER
from ..gaussians4d.densify import Strategy4D, visible_somewhen
from ..gaussians4d.init import (MaskInitConfig, component_velocities, points_from_masks,
                                points_from_sfm)
from ..gaussians4d.model import PARAM_NAMES, Gaussians4D
from ..gaussians4d.render import composite, raster_sliced, render_dynamic, render_joint, render_static
from ..gaussians4d.rigid import RigidLayer
from ..gaussians4d.static_layer import StaticLayer
from ..progress import LogProgress
from .budget import ErrorDrivenBudget, refine_stop_step
from .rigid_train import RigidTraining
from .config import DynamicConfig
from .training_views import DynamicScene
from ..train.schedule import planned_iterations
from ..train.holdout import split_holdout
from ..runtime import keep_freed_memory
from ..train.inputs import as_float_image
from ..train.losses import photometric_loss
from .loss import footprint_box, photometric_loss_in_box
from ..train.visible_adam import VisibleAdam

@dataclass
class DynamicResult:
    model: Gaussians4D
    demoted: StaticLayer                      # 3D Gaussians demoted from the 4D layer
    curves: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)


def scene_extent(scene: DynamicScene, static_depth_median: float | None) -> float:
    """3DGS's extent: 1.1 x the camera centres' radius; for a (nearly) fixed camera, half
    the median static depth (or 1) instead."""
    ids = scene.train_ids()
    centers = torch.linalg.inv(scene.viewmats[ids].double())[:, :3, 3]
    radius = float((centers - centers.mean(0)).norm(dim=-1).max()) if len(ids) else 0.0
    floor = 0.5 * static_depth_median if static_depth_median else 0.5
    return max(1.1 * radius, floor)


def training_frames(scene: DynamicScene, holdout_every: int) -> list[int]:
    """Registered frames to train on: the hold-out rule of stage 05 (train/holdout.py)."""
    ids = scene.train_ids()
    return [ids[k] for k in split_holdout(ids, holdout_every)[0]]


def dynamic_area(scene: DynamicScene, ids: list[int], mode: str) -> int:
    """Dynamic pixels of the training frames the 4D layer covers (every pixel in all4d; not
    the rigid movers' pixels)."""
    if mode == "all4d":
        return len(ids) * scene.width * scene.height
    return int(four_d_masks(scene)[ids].sum())


def four_d_masks(scene: DynamicScene) -> Tensor:
    """[F,H,W] bool: the dynamic pixels the 4D layer covers (the rigid movers' left out)."""
    if scene.rigid_labels is None:
        return scene.masks
    return scene.masks & (scene.rigid_labels == 0)


def _optimizer(model: Gaussians4D, cfg: DynamicConfig, extent: float) -> torch.optim.Optimizer:
    lrs = {"means": cfg.lr_means * extent, "times": cfg.lr_time, "log_scales": cfg.lr_scales, "q_left": cfg.lr_quats,
           "q_right": cfg.lr_quats, "opacity_logits": cfg.lr_opacity, "sh": cfg.lr_sh}
    model.requires_grad_(True)
    groups = [{"params": [model.params[k]], "lr": lrs[k], "name": k} for k in PARAM_NAMES]
    if cfg.visible_adam:
        return VisibleAdam(groups, eps=1e-15)
    return torch.optim.Adam(groups, eps=1e-15, fused=True)  # one kernel a step


def make_strategy(cfg: DynamicConfig, times: Tensor, cap: int, refine_stop: int) -> Strategy4D:
    """The run's densification, from the stage's params (their one source of defaults);
    `cap` and `refine_stop` are the budget's (budget.py). No opacity reset in stage 06.
    Splits draw from a CPU generator of their own: deterministic, and resumable."""
    return Strategy4D(prune_opa=cfg.prune_opacity, grow_grad2d=cfg.grad2d, grow_scale3d=cfg.grow_scale3d,
                      prune_scale3d=cfg.prune_scale3d, refine_start_iter=cfg.refine_start,
                      refine_stop_iter=refine_stop, reset_every=NEVER, refine_every=cfg.refine_every,
                      cap_max=cap, generator=torch.Generator().manual_seed(cfg.seed), times=times)


def _step_lrs(opt: torch.optim.Adam, model: Gaussians4D, cfg: DynamicConfig, extent: float,
              step: int, total: int) -> None:
    """The position rate decays exponentially to lr_means_final (3DGS); the others are fixed."""
    f = min(step / max(total, 1), 1.0)
    lr = math.exp((1 - f) * math.log(cfg.lr_means * extent) + f * math.log(cfg.lr_means_final * extent))
    for g in opt.param_groups:
        if g["name"] == "means":
            g["lr"] = lr


def _initial_model(scene: DynamicScene, cfg: DynamicConfig, static_depth: list | None,
                   log) -> Gaussians4D:
    velocity = None
    if cfg.mode == "all4d":
        if scene.sfm_xyz is not None and len(scene.sfm_xyz) > 0:
            pts = points_from_sfm(scene.sfm_xyz, scene.sfm_rgb, seed=cfg.seed)
            log.info("06_dynamic: all4d init from %d SfM points at random times", len(pts["xyz"]))
        else:
            masks = [np.ones((scene.height, scene.width), bool) for _ in range(scene.n_frames)]
            depth = _camera_distance(scene)
            pts = points_from_masks(masks, [None] * scene.n_frames, _images(scene),
                                    scene.viewmats.numpy(), scene.K.numpy().astype(np.float64),
                                    scene.times.numpy(), _mask_cfg(cfg, fallback_depth=depth),
                                    seed=cfg.seed)
            log.info("06_dynamic: all4d without SfM points: %d pixel samples at depth %.3g",
                     len(pts["xyz"]), depth)
        time_std = cfg.all4d_time_std
    else:
        four_d = four_d_masks(scene)
        masks = [four_d[i].numpy() if bool(scene.registered[i]) else
                 np.zeros((scene.height, scene.width), bool) for i in range(scene.n_frames)]
        pts = points_from_masks(masks, static_depth, _images(scene), scene.viewmats.numpy(),
                                scene.K.numpy().astype(np.float64), scene.times.numpy(),
                                _mask_cfg(cfg, fallback_depth=_camera_distance(scene)), seed=cfg.seed)
        dt = 1.0 / max(scene.n_frames - 1, 1)
        time_std = cfg.init_time_std_frames * dt
        if cfg.init_velocity:
            velocity = torch.as_tensor(component_velocities(pts, scene.times.numpy()), dtype=torch.float32)
        log.info("06_dynamic: %d initial 4D Gaussians under the dynamic masks of %d frames%s",
                 len(pts["xyz"]), int(sum(m.any() for m in masks)),
                 ", moving with their mask component" if cfg.init_velocity else "")
    pts, velocity = _at_most(pts, velocity, cfg.max_gaussians, cfg.seed, log)
    return Gaussians4D.from_points(
        torch.as_tensor(pts["xyz"], dtype=torch.float32), torch.as_tensor(pts["t"], dtype=torch.float32),
        torch.as_tensor(pts["rgb"], dtype=torch.float32),
        torch.as_tensor(pts["spacing"], dtype=torch.float32), time_std, opacity=cfg.init_opacity,
        sh_degree=cfg.sh_degree, time_degree=cfg.time_degree, velocity=velocity)


def _at_most(pts: dict, velocity, n_max: int, seed: int, log):
    """A seeded subsample of the initial samples down to n_max (max_gaussians holds from the
    start: a long clip's samples per frame would pass it, 300 x 600 frames = 180k); their
    spacing, the initial scale, grows with the thinning (samples per area)."""
    n = len(pts["xyz"])
    if n <= n_max:
        return pts, velocity
    keep = np.sort(np.random.default_rng(seed).choice(n, int(n_max), replace=False))
    out = {k: (v[keep] if isinstance(v, np.ndarray) and len(v) == n else v) for k, v in pts.items()}
    out["spacing"] = out["spacing"] * float(np.sqrt(n / n_max))
    log.info("06_dynamic: %d initial samples thinned to max_gaussians %d", n, n_max)
    return out, (velocity[torch.as_tensor(keep)] if velocity is not None else None)


def _mask_cfg(cfg: DynamicConfig, fallback_depth: float) -> MaskInitConfig:
    return MaskInitConfig(points_per_frame=cfg.init_points_per_frame,
                          pixels_per_point=cfg.init_pixels_per_point, fallback_depth=fallback_depth)


def _images(scene: DynamicScene) -> list[np.ndarray]:
    return [scene.image(i).numpy() for i in range(scene.n_frames)]


def _camera_distance(scene: DynamicScene) -> float:
    """Median distance of the camera centres from the origin of the normalised frame (where
    the scene is): a depth guess when nothing better exists."""
    c = torch.linalg.inv(scene.viewmats.double())[:, :3, 3]
    d = float(c.norm(dim=-1).median())
    return d if d > 1e-3 else 1.0


@torch.no_grad()
def static_renders(layer: StaticLayer | None, scene: DynamicScene, backend: str,
                   width: int | None = None, height: int | None = None) -> tuple[Tensor, Tensor]:
    """I_static [F,H,W,3] uint8 on the CPU (over scene.background; `static_frame` gives frame i
    as float32 on a device) and expected depth [F,H,W] float32 (0 = none) of every frame; the
    background colour alone without a layer.

    Why bytes: the frozen static render is what background/ writes (as uint8) and a constant
    of 06's loss; rounding it costs at most 0.5/255 per channel (~59 dB), and a 600-frame clip
    at 480x270 holds 233 MB instead of 933 MB (filled in place, not stacked from a list)."""
    w, h = width or scene.width, height or scene.height
    dev = layer.means.device if layer is not None else torch.device("cpu")
    K = scene.K_at(w, h).to(dev)
    F = scene.n_frames
    bg = scene.background.reshape(1, 1, 3).to(dev)
    cols = torch.empty(F, h, w, 3, dtype=torch.uint8)
    depths = torch.zeros(F, h, w)
    if layer is None or len(layer) == 0:
        cols[:] = _to_u8(bg.expand(h, w, 3)).cpu()
        return cols, depths
    covars = layer.covars  # the same for every view
    for i in range(F):
        r = render_static(layer, scene.viewmats[i].to(dev), K, w, h, backend, covars=covars)
        cols[i] = _to_u8(r["color"] + (1 - r["alpha"]) * bg).cpu()
        depths[i] = r["depth"].reshape(h, w).cpu()
    return cols, depths


def _to_u8(img: Tensor) -> Tensor:
    return (img.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8)


def static_frame(i_static: Tensor, i: int, device) -> Tensor:
    """Frame i of static_renders' I_static, float32 [H,W,3] in [0,1] on `device`."""
    return as_float_image(i_static[i].to(device))


def background_loss(a_dyn: Tensor, mask: Tensor, alpha_max: float) -> Tensor:
    """mean over pixels outside `mask` [H,W] of -log(1 - min(A_dyn, alpha_max)); 0 if none."""
    outside = ~mask
    if not bool(outside.any()):
        return a_dyn.sum() * 0.0
    a = a_dyn[..., 0][outside].clamp(0.0, alpha_max)
    return -torch.log1p(-a).mean()


def _psnr(a: Tensor, b: Tensor) -> float:
    mse = float(((a.detach() - b) ** 2).mean())
    return 10 * math.log10(1.0 / max(mse, 1e-12))


def train_dynamic(scene: DynamicScene, static: StaticLayer | None, cfg: DynamicConfig,
                  log, progress=None, checkpoint=None, device: str = "cpu",
                  preview=None, rigid: RigidLayer | None = None) -> DynamicResult:
    """Train the dynamic layer; see the module docstring. `progress(iterable, total, desc)`
    wraps the step loop (a tqdm); `checkpoint` is the runner's Checkpoint (or None);
    `device` "cpu" or "cuda" (the scene stays on the CPU, one frame at a time goes over).
    The returned model and demoted layer are on the CPU. `preview(model, i_static, info)` is
    called once after `preview_after_s` seconds (train/preview.py). `rigid`: the rigid movers
    (rigid_init.py; their pixels in scene.rigid_labels), trained with the 4D layer
    (rigid_train.py) and returned with it as `model.rigid`; None or empty: none."""
    keep_freed_memory()
    dev = torch.device(device)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    ids = training_frames(scene, cfg.holdout_every)
    if not ids:
        raise DshgsError("06_dynamic: no registered frame to train on; check 04_sfm's log")
    hybrid = cfg.mode == "hybrid"
    if hybrid and static is None:
        raise DshgsError("06_dynamic: mode=hybrid needs the 05_static model; or set mode=all4d")
    layer = static.to(dev) if (hybrid and static is not None) else None
    demoted = StaticLayer.empty(cfg.sh_degree).to(dev)
    t_start = time.perf_counter()

    i_static, depth = static_renders(layer, scene, cfg.backend)
    depth_list = [d.numpy() for d in depth] if hybrid else None
    med = float(depth[depth > 0].median()) if hybrid and bool((depth > 0).any()) else None
    extent = scene_extent(scene, med)
    log.info("06_dynamic: scene extent %.3g (normalised units)", extent)

    iterations = planned_iterations(cfg, len(ids))
    total = iterations + max(cfg.retrain_iters, 0)
    start_step = 0
    resumed = checkpoint.load() if checkpoint is not None else None
    if resumed is not None:
        state, start_step = resumed
        model = Gaussians4D.from_state_dict(state["model"]).to(dev)
        demoted = StaticLayer.from_arrays(state["demoted"]).to(dev)
        gen.set_state(state["gen"])
        if state.get("rigid") is not None:
            rigid = RigidLayer.from_state_dict(state["rigid"]["layer"])
        log.info("06_dynamic: resumed at step %d with %d 4D Gaussians", start_step, len(model))
    else:
        model = _initial_model(scene, cfg, depth_list, log).to(dev)
    del depth, depth_list  # only the initialisation needs the static depth
    n_init = len(model) if resumed is None else int(state["stats"]["initial"])
    opt = _optimizer(model, cfg, extent)
    budget = ErrorDrivenBudget.from_config(cfg, dynamic_area(scene, ids, cfg.mode), n_init)
    if resumed is not None and "budget" in state:
        budget.load_state_dict(state["budget"])
    refine_stop = refine_stop_step(cfg, iterations)
    spf = (f"{cfg.steps_per_frame:g} per training frame x {len(ids)} frames within "
           f"[{cfg.min_iterations}, {cfg.iterations}]" if cfg.steps_per_frame > 0 else "iterations")
    log.info("06_dynamic: %d steps (%s), densifying until step %d; 4D Gaussian cap %d, raised x%g when "
             "the dynamic PSNR trend falls under %g dB an interval at the cap, up to %d (%.2f per dynamic pixel, "
             "max_gaussians %d)",
             iterations, spf, refine_stop, budget.cap, cfg.budget_growth, cfg.budget_gain_db, budget.ceiling,
             cfg.gaussians_per_dynamic_pixel, cfg.max_gaussians)
    times = scene.times.to(dev)
    strategy = make_strategy(cfg, times, budget.cap, refine_stop)
    sstate = strategy.initialize_state(scene_scale=extent)
    rt = None
    if rigid is not None and len(rigid):
        rt = RigidTraining(rigid, cfg, scene, ids, extent, refine_stop, dev)
        if resumed is not None and state.get("rigid") is not None:
            rt.load_state_dict(state["rigid"])
        model.extra["rigid"] = rt.layer  # drawn with the slice by every render of the model
        log.info("06_dynamic: %d rigid movers, %d 3D Gaussians in their frames, capped at %d",
                 rt.layer.n_objects, len(rt.layer), rt.strategy.cap_max)
    curves = {"step": [], "loss": [], "l_bg": [], "psnr": [], "gaussians": [], "seconds": []}
    stats = {"initial": n_init, "demoted": 0, "pruned_never_visible": 0, "refinements": []}
    if resumed is not None:
        opt.load_state_dict(state["opt"])
        sstate = {k: (v.to(dev) if isinstance(v, Tensor) else v) for k, v in state["strategy"].items()}
        strategy.generator.set_state(state["split_rng"])
        curves, stats = state["curves"], state["stats"]
    full_static = layer.cat(demoted) if (layer is not None and len(demoted)) else layer
    if len(demoted):
        i_static, _ = static_renders(full_static, scene, cfg.backend)

    Kt = scene.K.to(dev)
    bg = scene.background.to(dev)
    demote_step = int(cfg.demote_at * iterations) if (hybrid and cfg.demote) else -1
    ones = torch.ones(scene.height, scene.width, device=dev)
    order: list[int] = list(state.get("order", [])) if resumed is not None else []
    steps = range(start_step, total)
    # without a progress function (off a terminal) log lines still say how training goes
    bar = (progress or partial(LogProgress, log=log))(steps, total=total - start_step, desc="06_dynamic")
    for step in bar:
        if not model.has_content():
            log.info("06_dynamic: no 4D Gaussian left at step %d; stopping", step)
            break
        if not order:
            order = [ids[j] for j in torch.randperm(len(ids), generator=gen).tolist()]
        i = order.pop()
        t = float(scene.times[i])
        V = scene.viewmats[i].to(dev)
        _step_lrs(opt, model, cfg, extent, step, iterations)
        if rt is not None:
            _step_lrs(rt.opt, model, cfg, extent, step, iterations)
        gt = scene.image(i).to(dev)
        if cfg.composite == "joint" and full_static is not None and len(full_static):
            r = render_joint(model, t, full_static, V, Kt, scene.width, scene.height, cfg.backend)
            pred = r["color"] + (1 - r["alpha"]) * bg
            a_dyn = r["dyn_share"]
            loss, _ = photometric_loss(pred, gt, ones, cfg.ssim_lambda)
        else:
            r = render_dynamic(model, t, V, Kt, scene.width, scene.height, cfg.backend, frame=i)
            pred, a_dyn = composite(r["color"], r["alpha"], static_frame(i_static, i, dev)), r["alpha"]
            # outside the layer's footprint the image is the frozen static render: the loss
            # there has no gradient, so it is computed on the footprint only (exact)
            loss = photometric_loss_in_box(pred, gt, footprint_box(r["alpha"]), cfg.ssim_lambda)
        if step < iterations:  # the budget's error: the movers' pixels (every pixel in all4d)
            with torch.no_grad():
                m_dyn = ones if not hybrid else scene.masks[i].to(dev)
                budget.observe(float((((pred - gt) ** 2).sum(-1) * m_dyn).sum()), 3.0 * float(m_dyn.sum()))
        l_bg = torch.zeros((), device=dev)
        w_bg = cfg.bg_weight * (cfg.retrain_bg_scale if step >= iterations else 1.0)
        if hybrid and w_bg > 0:
            l_bg = background_loss(a_dyn, scene.masks[i].to(dev), cfg.bg_alpha_max)
            loss = loss + w_bg * l_bg
        if rt is not None:
            loss = loss + rt.smoothness_loss(i)
        if r["means2d"] is None or not loss.requires_grad:
            continue
        loss.backward()
        if rt is not None:
            rt.step(r, i, step)
        if len(model) == 0:  # rigid movers only: nothing 4D to step or densify
            continue
        if cfg.visible_adam:  # the rows this frame rendered (in the view, radius > 0)
            opt.step(r["index"][(r["radii"] > 0).all(-1).to(r["index"].device)])
        else:
            opt.step()
        opt.zero_grad(set_to_none=True)

        # the render drew the rows r["index"] (its means2d's first entries); the retraining
        # pass (step >= iterations) is past refine_stop, so it does not densify
        done = strategy.step_post_backward(model.params, opt, sstate, step, {
            "means2d": r["means2d"], "radii": r["radii"][None], "index": r["index"],
            "width": scene.width, "height": scene.height, "n_cameras": 1})
        if cfg.prune_blend_share > 0 and step + 1 == strategy.refine_stop_iter:
            n_drop = prune_insignificant_4d(model, opt, sstate, scene, ids, cfg)
            stats["significance_pruned"] = n_drop
            log.info("06_dynamic: densification over at step %d: pruned %d 4D Gaussians holding %g %% of the "
                     "blending weight, %d left", step + 1, n_drop, 100 * cfg.prune_blend_share, len(model))
        if strategy.refines_at(step):
            info = {k: done[k] for k in ("cloned", "split", "pruned", "capped")}
            info["step"], info["gaussians"] = step, len(model)
            strategy.cap_max = budget.after_refine(step, info["capped"], len(model))
            info["cap"] = strategy.cap_max
            stats["refinements"].append(info)
        if step == demote_step:
            demoted, full_static, i_static = _demote(model, opt, demoted, layer, scene, cfg,
                                                     stats, log)
            sstate = strategy.initialize_state(scene_scale=extent)  # statistics restart, as after a refinement
        if step % cfg.log_every == 0 or step == total - 1:
            curves["step"].append(step)
            with torch.no_grad():  # the whole frame's loss (the training loss may be a crop's)
                full_loss = photometric_loss(pred.detach(), gt, ones, cfg.ssim_lambda)[0] + w_bg * l_bg
            curves["loss"].append(float(full_loss))
            curves["l_bg"].append(float(l_bg.detach()))
            curves["psnr"].append(_psnr(pred, gt))
            curves["gaussians"].append(len(model))
            curves["seconds"].append(time.perf_counter() - t_start)
            if hasattr(bar, "set_postfix"):
                bar.set_postfix(loss=f"{curves['loss'][-1]:.4f}", psnr=f"{curves['psnr'][-1]:.2f}",
                                n=len(model))
        if preview is not None and cfg.preview_after_s > 0 and step + 1 < total \
                and time.perf_counter() - t_start >= cfg.preview_after_s:
            preview(model, i_static, {"step": step + 1, "planned_steps": total, "gaussians": len(model),
                                      "seconds": round(time.perf_counter() - t_start, 1),
                                      "train_psnr": curves["psnr"][-1] if curves["psnr"] else None})
            preview = None
        if checkpoint is not None and checkpoint.due(step + 1):
            checkpoint.save({"model": model.state_dict(), "opt": opt.state_dict(),
                             "strategy": {k: (v.cpu() if isinstance(v, Tensor) else v) for k, v in sstate.items()},
                             "split_rng": strategy.generator.get_state(), "gen": gen.get_state(),
                             "demoted": demoted.arrays(), "curves": curves,
                             "stats": stats, "order": list(order), "budget": budget.state_dict(),
                             "rigid": rt.state_dict() if rt is not None else None},
                            step + 1)

    # never-visible Gaussians cost parameters and render nothing
    with torch.no_grad():
        seen = visible_somewhen(model.params, times)
        if not bool(seen.all()):
            stats["pruned_never_visible"] += int((~seen).sum())
            remove(model.params, None, None, ~seen)
    model.requires_grad_(False)
    out = model.to("cpu")
    if rt is not None:
        out.extra["rigid"], stats["rigid_pruned"] = rt.finish()
        stats["rigid_gaussians"] = len(out.rigid)
    stats["train_seconds"] = time.perf_counter() - t_start
    stats["final"] = len(model)
    stats["extent"] = extent
    stats["budget"] = budget.cap
    stats["budget_ceiling"] = budget.ceiling
    stats["budget_trace"] = budget.trace
    stats["planned_steps"] = iterations
    stats["refine_stop"] = refine_stop
    stats["train_frames"] = list(ids)
    return DynamicResult(out, demoted.to("cpu"), curves, stats)


def prune_insignificant_4d(model: Gaussians4D, opt, sstate, scene: DynamicScene, ids: list[int],
                           cfg: DynamicConfig) -> int:
    """Drop the 4D Gaussians of least blending weight summed over the training frames, each
    frame's slice at its time, that together make at most prune_blend_share of it (the 3D
    rule of gaussians/significance.py on the sliced layer); returns how many."""
    from ..gaussians.significance import least_significant, render_weights

    dev = model.device
    total = torch.zeros(len(model), dtype=torch.float64)
    K = scene.K.to(dev)
    for i in ids:
        with torch.no_grad():
            s = model.at_time(float(scene.times[i]))
        if s["index"].numel() == 0:
            continue
        V = scene.viewmats[i].to(dev)

        def render(ones, s=s, V=V):
            img, _, _ = raster_sliced(s["means"], s["covars"], s["opacities"], ones, V, K, scene.width,
                                scene.height, cfg.backend)
            return img[0, ..., 0]
        total.index_add_(0, s["index"].cpu(), render_weights(render, int(s["index"].numel()), dev))
    drop = least_significant(total, cfg.prune_blend_share).to(dev)
    if int(drop.sum()):
        remove(model.params, opt, sstate, drop)
    return int(drop.sum())


def _demote(model, opt, demoted, layer, scene, cfg, stats, log):
    dcfg = DemoteConfig(cfg.demote_time_scale, 0.5, cfg.demote_motion)
    times = scene.times.to(model.device)
    mask = time_invariant(model, times, dcfg)
    n = int(mask.sum())
    if n:
        demoted = demoted.cat(to_static(model, torch.nonzero(mask).flatten(), times))
        remove(model.params, opt, None, mask)
        log.info("06_dynamic: demoted %d time-invariant 4D Gaussians to 3D", n)
    stats["demoted"] += n
    full = layer.cat(demoted) if len(demoted) else layer
    i_static, _ = static_renders(full, scene, cfg.backend)
    return demoted, full, i_static
