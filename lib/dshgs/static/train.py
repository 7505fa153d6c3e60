"""Static 3D Gaussian splatting on static pixels only (paper §3.3).

One frame per step in a seeded random order (a fresh permutation of the training frames
every epoch), loss (1 - lambda) L1 + lambda D-SSIM on the static pixels of that frame
(`losses.py`), one Adam per parameter group with the 3DGS learning rates (means' rate
decays log-linearly to 1/100), and gsplat's default densification strategy. Masked pixels
give no gradient, so the screen-space gradients that drive densification come from
static pixels only.

Everything lives in the normalised scene frame (`cameras.Normalization`), where the
scene's radius is about 1: `extent` (default 1.0) plays the part of 3DGS's
"cameras_extent" for the means' learning rate and the clone/split/prune size thresholds.

Deterministic for a seed: torch's global RNG (used by splits) is seeded and saved in
checkpoints; the frame order and the random backgrounds come from per-epoch / per-step
generators, so a resumed run draws the same numbers as an uninterrupted one.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor

from ..errors import DshgsError
from .config import StaticConfig
from ..gaussians.model import GaussianModel
from ..gaussians.strategy import NEVER, DefaultStrategy
from ..train.schedule import planned_iterations
from ..train.cameras import Cameras
from ..runtime import keep_freed_memory
from ..train.inputs import as_float_image
from ..train.losses import masked_psnr, photometric_loss
from ..train.pose_opt import PoseDeltas, make_pose_optimizer, render_refined

@dataclass
class TrainData:
    """What a training run sees, all at the training size.

    images [C,H,W,3] (uint8, or float in [0,1]) and weights [C,H,W] (bool or float,
    1 = static pixel) of the registered frames, in `cams` order; train / holdout: indices
    into them. uint8/bool keep a long sequence small; one frame at a time is made float.
    """
    images: Tensor
    weights: Tensor
    cams: Cameras
    train: list[int]
    holdout: list[int]

    def image(self, k: int, device: torch.device | str = "cpu") -> Tensor:
        """float32 [H,W,3] in [0,1]."""
        return as_float_image(self.images[k].to(device))

    def weight(self, k: int, device: torch.device | str = "cpu") -> Tensor:
        """float32 [H,W], 1 = static."""
        return self.weights[k].to(device).float()


@dataclass
class TrainResult:
    model: GaussianModel
    steps: int
    wall_seconds: float           # training time (the evaluation for the curves excluded)
    curves: dict[str, list]       # see `_new_curves`
    resumed_from: int | None      # the step a checkpoint brought the run to, if any
    ms_per_step: dict = field(default_factory=dict)  # `StepTimer.ms_per_step`
    planned_steps: int = 0            # `planned_iterations` of the run
    views: int = 0                    # `distinct_views` of the training frames the plan counted
    densify_every: int = 0            # the strategy's interval (`densify_interval`)
    stopped_early: int | None = None  # the step an early stop ended the run at, if it did
    relocated: int = 0                # Gaussians retired at the cap for growth (relocate_at_cap)
    poses: "PoseDeltas | None" = None  # the learned pose deltas of data.cams (pose_opt), else None
    growth_ended: int | None = None   # the step the growth rule (growth_gain_db) ended densification at
    significance_pruned: int = 0      # Gaussians dropped when densification ended (prune_blend_share)


class StepTimer:
    """Wall time of each part of a training step, summed over steps (CPU torch runs
    synchronously, so perf_counter between calls is the part's time; on CUDA the parts
    are only as exact as the kernels' queueing allows). Parts: raster_fwd, raster_bwd,
    loss (forward and backward), optimizer, densify (the strategy's bookkeeping and
    refinement). The process CPU time of each part is kept too (`cpu_ms`): on a shared
    machine it is the steadier number."""
    PARTS = ("raster_fwd", "raster_bwd", "loss", "optimizer", "densify")

    def __init__(self):
        self.total = dict.fromkeys(self.PARTS, 0.0)
        self.cpu = dict.fromkeys(self.PARTS, 0.0)
        self.steps = 0
        self._t = self._c = 0.0

    def start(self) -> None:
        self.steps += 1
        self._t, self._c = time.perf_counter(), time.process_time()

    def lap(self, part: str) -> None:
        now, cpu = time.perf_counter(), time.process_time()
        self.total[part] += now - self._t
        self.cpu[part] += cpu - self._c
        self._t, self._c = now, cpu

    def ms_per_step(self) -> dict:
        n = max(self.steps, 1)

        def per_step(total: dict) -> dict:
            out = {k: round(1e3 * v / n, 2) for k, v in total.items()}
            out["total"] = round(sum(out.values()), 2)
            raster = out["raster_fwd"] + out["raster_bwd"]
            out["non_raster_share"] = round(1 - raster / out["total"], 3) if out["total"] > 0 else 0.0
            return out

        return {**per_step(self.total), "cpu_ms": per_step(self.cpu), "steps": self.steps}

    def summary(self) -> str:
        m = self.ms_per_step()
        return (", ".join(f"{k} {m[k]:.1f}" for k in self.PARTS)
                + f"; total {m['total']:.1f}, non-raster {100 * m['non_raster_share']:.0f} %")


SAME_VIEW_TOL = 1e-6  # max |viewmat difference| (normalised units) of two frames seen from one camera


def distinct_views(viewmats: Tensor, index: list[int]) -> int:
    """How many different cameras the frames `index` are seen from. The static scene gains
    a constraint from each new viewpoint, not from each frame: a camera that does not move
    (04's `fixed` mode writes one shared pose) gives one view however long the clip, and
    more steps on it only refit the same image. A frame is a new view when its pose differs
    from the previous frame's (in frame order) by more than SAME_VIEW_TOL: linear in the
    frames, and a camera that stops on a tripod, moves and stops again gives two."""
    if not index:
        return 0
    v = viewmats[torch.as_tensor(sorted(index), dtype=torch.long)].double().reshape(len(index), -1)
    moved = (v[1:] - v[:-1]).abs().amax(dim=1) > SAME_VIEW_TOL
    return 1 + int(moved.sum())


def early_stop_due(cfg: StaticConfig, eval_steps: list[int], eval_psnr: list[float]) -> bool:
    """True when the last `early_stop_patience` evaluations at or after min_iterations
    all fell short of the best earlier one by early_stop_delta (read from the curves, so
    a resumed run decides as an uninterrupted one)."""
    n = cfg.early_stop_patience
    if n <= 0 or len(eval_psnr) <= n or eval_steps[-1] < cfg.min_iterations:
        return False
    vals = [v for v in eval_psnr if math.isfinite(v)]
    if len(vals) != len(eval_psnr):
        return False
    best_before = max(eval_psnr[:-n])
    return max(eval_psnr[-n:]) < best_before + cfg.early_stop_delta


def growth_end(cfg: StaticConfig, eval_steps: list[int], eval_psnr: list[float], start: int) -> int | None:
    """The step at which densification ends by the growth rule, or None while it goes on.

    After the first densification (`start`), at each held-out evaluation: if the best
    held-out PSNR so far is less than `growth_gain_db` above the best of `growth_window`
    evaluations before, growth has stopped paying and ends at that evaluation's step. A
    held-out frame is the one measure of whether a Gaussian adds detail or only fits the
    training views; training PSNR keeps rising with the count. Read from the curves, so a
    resumed run ends growth where an uninterrupted one did."""
    g, n = cfg.growth_gain_db, cfg.growth_window
    if g <= 0:
        return None
    best = []
    for s, p in zip(eval_steps, eval_psnr):
        if not math.isfinite(p):
            return None  # no held-out measure to decide by
        best.append(max(best[-1], p) if best else p)
        i = len(best) - 1
        if s > start and i >= n and eval_steps[i - n] > start and best[i] < best[i - n] + g:
            return s
    return None


@torch.no_grad()
def refined_viewmats(data: TrainData, poses, device) -> Tensor:
    """data.cams' world_to_camera [C,4,4] on `device`, with the learned pose deltas if any."""
    vm = data.cams.viewmats.to(device)
    return poses.refined(vm.to(poses.xi.device)).to(device) if poses is not None else vm


def prune_insignificant(model: GaussianModel, optimizers, sstate, data: TrainData, poses,
                        cfg: StaticConfig, device) -> int:
    """Drop the Gaussians of least blending weight over the training views (at the poses as
    refined so far, static pixels only) that make at most prune_blend_share of it; returns
    how many (gaussians/significance.py)."""
    from ..gaussians.ops import remove
    from ..gaussians.significance import blend_weights, least_significant

    idx = torch.as_tensor(data.train, dtype=torch.long)
    vm = refined_viewmats(data, poses, device)[idx.to(device)]
    w = blend_weights(model.means, model.params["quats"], model.scales, model.opacities, vm,
                      data.cams.Ks[idx].to(device), data.cams.width, data.cams.height,
                      [data.weight(k, device) for k in data.train])
    drop = least_significant(w, cfg.prune_blend_share).to(model.means.device)
    if int(drop.sum()):
        remove(model.params, optimizers, sstate, drop)
    return int(drop.sum())


def scale_intrinsics(Ks: Tensor, sx: float, sy: float) -> Tensor:
    """Ks [C,3,3] for an image scaled by (sx, sy) (COLMAP convention: no half-pixel offset)."""
    S = torch.tensor([[sx, 0, 0], [0, sy, 0], [0, 0, 1]], dtype=Ks.dtype, device=Ks.device)
    return S @ Ks


def downsample_target(gt: Tensor, weight: Tensor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """A training frame [H,W,3] and its static weight [H,W] at width x height (area
    averaging); a coarse pixel is supervised only when all the fine pixels under it are."""
    g = torch.nn.functional.interpolate(gt.permute(2, 0, 1)[None], size=(height, width), mode="area")
    w = torch.nn.functional.interpolate(weight[None, None], size=(height, width), mode="area")
    return g[0].permute(1, 2, 0).contiguous(), (w[0, 0] >= 1 - 1e-6).to(weight.dtype)


def background_color(kind: str, step: int, seed: int) -> Tensor:
    """[3] float32 background of `step` (random: uniform, from a generator seeded by the step)."""
    if kind == "black":
        return torch.zeros(3)
    if kind == "white":
        return torch.ones(3)
    g = torch.Generator().manual_seed(_mix(seed, step, 0xB6))
    return torch.rand(3, generator=g)


def eval_background(kind: str) -> Tensor:
    """Renders outside training: white for a white-trained model, else black."""
    return torch.ones(3) if kind == "white" else torch.zeros(3)


def frame_at(step: int, train: list[int], seed: int) -> int:
    """The training frame of `step`: a permutation of `train` per epoch, seeded by (seed, epoch)."""
    n = len(train)
    epoch, k = divmod(step, n)
    g = torch.Generator().manual_seed(_mix(seed, epoch, 0x0F))
    return train[int(torch.randperm(n, generator=g)[k])]


def _mix(seed: int, n: int, salt: int) -> int:
    return (seed * 1_000_003 + n * 7919 + salt) % (2 ** 63)


def initial_model(points: np.ndarray, colors: np.ndarray, cfg: StaticConfig,
                  log=None) -> GaussianModel:
    """Gaussians at the (normalised) points [M,3] with colours uint8 [M,3], plus
    `random_init` random grey points; random ones only (5000) when there are < 100 points.
    More points than max_gaussians are subsampled (seeded)."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    col = np.asarray(colors, np.uint8).reshape(-1, 3)
    rng = np.random.default_rng(cfg.seed)
    n_random = cfg.random_init
    if len(pts) < 100 and n_random == 0:
        n_random = 5000
        if log:
            log.info(f"05_static: only {len(pts)} SfM points; adding {n_random} random ones in the unit cube")
    if n_random > 0:
        pts = np.concatenate([pts, rng.uniform(-1, 1, (n_random, 3))])
        col = np.concatenate([col, np.full((n_random, 3), 128, np.uint8)])
    if len(pts) > cfg.max_gaussians:
        keep = np.sort(rng.choice(len(pts), cfg.max_gaussians, replace=False))
        if log:
            log.info(f"05_static: {len(pts)} initial points > max_gaussians; keeping {len(keep)}")
        pts, col = pts[keep], col[keep]
    return GaussianModel.from_points(torch.from_numpy(pts).float(), torch.from_numpy(col),
                                     sh_degree=cfg.sh_degree, init_opacity=cfg.init_opacity)


def densify_stop_step(cfg: StaticConfig, total: int) -> int:
    """The last densification step: `densify_until` of the planned steps (the model must
    stop growing early enough for the last third to refine what it has), at most
    densify_stop."""
    return min(cfg.densify_stop, int(round(cfg.densify_until * total)))


def densify_interval(cfg: StaticConfig, n_train: int) -> int:
    """Steps between densifications: densify_every, and at least densify_epochs passes over
    the n_train training frames.

    Why: a decision weighs the screen-space gradient each Gaussian met since the last one.
    Within an epoch that is a random subset of its views; after one, every view. And with a
    budget per frame, an interval in steps alone gives a clip at four times the frame rate
    four times the rounds over the same scene, so the model (and every step's cost) would
    grow with the frame count rather than with what the scene holds (bench_scale.py: 2.8k
    Gaussians at 25 frames, 99k at 400, same camera path). In epochs, the rounds follow the
    steps per frame."""
    return max(cfg.densify_every, int(math.ceil(cfg.densify_epochs * n_train)))


def make_strategy(cfg: StaticConfig, total: int, n_train: int) -> DefaultStrategy:
    return DefaultStrategy(prune_opa=cfg.prune_opacity, grow_grad2d=cfg.densify_grad,
                           refine_start_iter=cfg.densify_start,
                           refine_stop_iter=densify_stop_step(cfg, total) + 1,
                           refine_every=densify_interval(cfg, n_train),
                           reset_every=cfg.opacity_reset_every if cfg.opacity_reset_every > 0 else NEVER,
                           cap_max=cfg.max_gaussians, relocate_frac=cfg.relocate_at_cap)


def _new_curves() -> dict[str, list]:
    # per step: step, wall (s, training time so far), loss, psnr (training frame, static px);
    # per evaluation: eval_step, eval_wall, eval_psnr (mean over the held-out frames of
    # eval_subset), n_gaussians.
    return {k: [] for k in ("step", "wall", "loss", "psnr", "eval_step", "eval_wall",
                            "eval_psnr", "eval_gaussians")}


@torch.no_grad()
def render_frames(model: GaussianModel, cams: Cameras, positions: list[int], sh_degree: int,
                  background: Tensor) -> tuple[Tensor, Tensor]:
    """Render cameras `positions` of `cams` one by one: colours [n,H,W,3] clamped to [0,1],
    alphas [n,H,W]."""
    dev = model.means.device
    cols, alps = [], []
    for k in positions:
        c, a, _ = model.render(cams.viewmats[k:k + 1].to(dev), cams.Ks[k:k + 1].to(dev),
                               cams.width, cams.height, sh_degree=sh_degree,
                               backgrounds=background.to(dev)[None])
        cols.append(c[0].clamp(0, 1).cpu())
        alps.append(a[0, ..., 0].cpu())
    if not cols:
        return torch.zeros(0, cams.height, cams.width, 3), torch.zeros(0, cams.height, cams.width)
    return torch.stack(cols), torch.stack(alps)


def eval_subset(holdout: list[int], n: int) -> list[int]:
    """At most n of the held-out positions, evenly spread over them, first and last kept (n <= 0:
    all). Why: the curves evaluate every `eval_every` steps, so rendering every held-out frame
    costs steps x frames, quadratic in the clip at a fixed budget per frame (a 600-frame clip
    at 4000 steps: 40 x 75 renders, three quarters of a forward pass per training step)."""
    if n <= 0 or len(holdout) <= n:
        return list(holdout)
    pick = np.unique(np.linspace(0, len(holdout) - 1, n).round().astype(int))
    return [holdout[i] for i in pick]


def frame_psnr(model, data: TrainData, k: int, sh_degree: int, bg: Tensor) -> float | None:
    """PSNR of position k's render over its static pixels at the training size (None: none static)."""
    w = data.weight(k)
    if float(w.sum()) <= 0:
        return None
    img, _ = render_frames(model, data.cams, [k], sh_degree, bg)
    return masked_psnr(img[0], data.image(k), w)


def neighbour_deltas(xi: Tensor, train: list[int], positions: list[int]) -> Tensor:
    """[len(positions), 6]: for each camera position not trained on, the mean pose delta of
    the nearest trained camera before and after it (one of them at a clip's end).

    Why: with pose_opt the Gaussians and the trained cameras drift together in a gauge the
    loss cannot see (the mean rigid motion is removed, a similarity-like bend is not), so a
    held-out frame rendered at 04's pose measures that drift, not the model: on the synth
    courtyard (exact poses) frame 4 read 26.9 dB at its own pose, 32.4 dB with its
    neighbours' deltas, 32.4 dB fitted to the model (40 Adam steps). The neighbours share the
    drift; the evaluation takes theirs for free."""
    tr = sorted(train)
    out = torch.zeros(len(positions), 6, dtype=xi.dtype, device=xi.device)
    for j, k in enumerate(positions):
        i = int(np.searchsorted(tr, k))
        nb = [tr[m] for m in (i - 1, i) if 0 <= m < len(tr)]
        if nb:
            out[j] = xi[nb].mean(0)
    return out


def _holdout_psnr(model, data: TrainData, sh_degree: int, bg: Tensor, frames: list[int], poses=None) -> float:
    """Mean static-pixel PSNR of held-out positions `frames`, each at 04's pose moved by its
    neighbours' learned deltas when the poses are refined (neighbour_deltas)."""
    if poses is not None and frames:
        from ..train.pose_opt import delta_matrix

        with torch.no_grad():
            d = delta_matrix(neighbour_deltas(poses.xi.detach(), data.train, frames)).cpu()
            vm = data.cams.viewmats.clone()
            vm[frames] = d @ vm[frames]
        data = TrainData(data.images, data.weights, replace(data.cams, viewmats=vm), data.train, data.holdout)
    psnrs = [p for p in (frame_psnr(model, data, k, sh_degree, bg) for k in frames) if p is not None]
    return float(np.mean(psnrs)) if psnrs else math.nan


def _state(model, optimizers, sstate, curves, wall, poses=None) -> dict[str, Any]:
    """A checkpoint: tensors and plain types only (torch.load(weights_only=True))."""
    return {"model": model.state(),
            "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
            "poses": None if poses is None else poses.xi.detach().cpu().clone(),
            "strategy": {k: (v.detach().cpu() if isinstance(v, Tensor) else v) for k, v in sstate.items()},
            "rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state() if torch.cuda.is_initialized() else None,
            "curves": curves, "wall": float(wall)}


def train_static(data: TrainData, points: np.ndarray, colors: np.ndarray, cfg: StaticConfig,
                 checkpoint=None, progress: Callable | None = None, log=None,
                 device: str | torch.device = "cpu",
                 stop_after: int | None = None, preview: Callable | None = None) -> TrainResult:
    """Train the static model. points [M,3] normalised, colors uint8 [M,3].

    checkpoint: the runner's Checkpoint (due/save/load) or None; a saved state is resumed.
    progress: like ctx.progress (iterable, total, desc) -> tqdm. stop_after: return after
    this many steps in total (for tests that simulate a kill). preview: called once as
    preview(model, poses, info) after `preview_after_s` seconds of training (train/preview.py).
    """
    keep_freed_memory()
    if not data.train:
        raise DshgsError("05_static: no training frame (every registered frame is held out)")
    device = torch.device(device)
    torch.manual_seed(cfg.seed)
    n_views = distinct_views(data.cams.viewmats, data.train)
    total = planned_iterations(cfg, n_views)
    strategy = make_strategy(cfg, total, len(data.train))
    start, resumed, wall, curves = 0, None, 0.0, _new_curves()
    loaded = checkpoint.load() if checkpoint is not None else None
    if loaded is not None:
        state, start = loaded
        model = GaussianModel.from_state(state["model"]).to(device)
        optimizers = model.make_optimizers(cfg.extent)
        for k, sd in state["optimizers"].items():
            if k in optimizers:  # "pose_opt" is restored with the deltas below
                optimizers[k].load_state_dict(sd)
        sstate = {k: (v.to(device) if isinstance(v, Tensor) else v) for k, v in state["strategy"].items()}
        torch.set_rng_state(state["rng"])
        if state.get("cuda_rng") is not None and device.type == "cuda":
            torch.cuda.set_rng_state(state["cuda_rng"])
        curves, wall, resumed = state["curves"], float(state["wall"]), start
        if log:
            log.info(f"05_static: resuming at step {start} with {len(model)} Gaussians")
    else:
        model = initial_model(points, colors, cfg, log).to(device)
        optimizers = model.make_optimizers(cfg.extent)
        sstate = strategy.initialize_state(scene_scale=cfg.extent)
    poses = pose_opt = None
    if cfg.pose_opt:
        poses = PoseDeltas(len(data.cams.frame_ids)).to(device)
        pose_opt = make_pose_optimizer(poses, cfg.pose_lr, cfg.pose_weight_decay)
        if loaded is not None and loaded[0].get("poses") is not None:
            with torch.no_grad():
                poses.xi.copy_(loaded[0]["poses"])
            if "pose_opt" in loaded[0]["optimizers"]:
                pose_opt.load_state_dict(loaded[0]["optimizers"]["pose_opt"])
    train_index = torch.as_tensor(data.train, dtype=torch.long, device=device)
    gaussian_opts = optimizers  # what densification edits; the pose optimiser steps beside them
    optimizers = {**optimizers, "pose_opt": pose_opt} if pose_opt is not None else optimizers
    viewmats, Ks = data.cams.viewmats.to(device), data.cams.Ks.to(device)
    W, H = data.cams.width, data.cams.height
    if log:
        views = (f"training frame x {len(data.train)} frames" if n_views == len(data.train) else
                 f"training view x {n_views} distinct camera(s) of {len(data.train)} frames")
        budget = (f"{cfg.steps_per_frame:g} per {views}, within "
                  f"[{cfg.min_iterations}, {cfg.iterations}]" if cfg.steps_per_frame > 0 else "iterations")
        log.info(f"05_static: {total} steps ({budget}), densifying every "
                 f"{strategy.refine_every} steps until step "
                 f"{densify_stop_step(cfg, total)}, at most {cfg.max_gaussians} Gaussians")
    end = total if stop_after is None else min(total, stop_after)
    stopped_early = None
    eval_frames = eval_subset(data.holdout, cfg.eval_frames)
    # the growth rule replayed on a resumed run's curves (it ends growth as the first run did)
    growth_stopped = growth_end(cfg, curves["eval_step"], curves["eval_psnr"], strategy.refine_start_iter)
    if growth_stopped is not None:
        strategy.refine_stop_iter = min(strategy.refine_stop_iter, growth_stopped + 1)

    todo = range(start, end)
    bar = progress(todo, total=len(todo), desc="05_static") if progress else todo
    t_last = time.perf_counter()
    recent: list[float] = []
    timer = StepTimer()
    coarse_end = int(round(cfg.coarse_fraction * total))
    Wc, Hc = max(W // 2, 8), max(H // 2, 8)
    Kc = scale_intrinsics(Ks, Wc / W, Hc / H)
    if log and coarse_end > start:
        log.info(f"05_static: steps {start}..{coarse_end} at {Wc}x{Hc} (coarse), then {W}x{H}")
    for step in bar:
        k = frame_at(step, data.train, cfg.seed)
        coarse = step < coarse_end
        GaussianModel.set_means_lr(optimizers, GaussianModel.means_lr(step, total, cfg.extent))
        deg = GaussianModel.sh_degree_at(step, cfg.sh_degree, max(cfg.sh_increase_every, 1))
        bg = background_color(cfg.background, step, cfg.seed).to(device)
        timer.start()
        K_k, W_k, H_k = (Kc, Wc, Hc) if coarse else (Ks, W, H)
        if poses is not None:  # the refined camera (pose_opt.render_refined)
            render, _, meta = render_refined(model, viewmats[k], poses.xi[k], K_k[k:k + 1], W_k, H_k, deg,
                                             backgrounds=bg[None])
        else:
            render, _, meta = model.render(viewmats[k:k + 1], K_k[k:k + 1], W_k, H_k, sh_degree=deg,
                                           backgrounds=bg[None])
        timer.lap("raster_fwd")
        strategy.step_pre_backward(model.params, gaussian_opts, sstate, step, meta)
        timer.lap("densify")
        gt, wk = data.image(k, device), data.weight(k, device)
        if coarse:
            gt, wk = downsample_target(gt, wk, Wc, Hc)
        # the loss on a detached copy of the render, so that its backward and the
        # rasterizer's can be timed apart (the gradients are the same as one backward)
        pred = render[0].detach().requires_grad_()
        loss, parts = photometric_loss(pred, gt, wk, cfg.ssim_lambda)
        loss.backward()
        timer.lap("loss")
        render[0].backward(pred.grad)
        timer.lap("raster_bwd")
        for name, opt in optimizers.items():
            if name == "pose_opt":  # only the camera this step rendered (PoseOptimizer)
                opt.set_progress(step / max(total - 1, 1))
                opt.step(torch.tensor([k], device=device))
            else:
                opt.step()
            opt.zero_grad(set_to_none=True)
        if poses is not None:
            poses.remove_mean_motion(viewmats, train_index)
        timer.lap("optimizer")
        strategy.step_post_backward(model.params, gaussian_opts, sstate, step, meta)
        if cfg.prune_blend_share > 0 and step + 1 == strategy.refine_stop_iter:
            pruned = prune_insignificant(model, gaussian_opts, sstate, data, poses, cfg, device)
            sstate["significance_pruned"] = pruned  # kept in checkpoints with the strategy's state
            if log:
                log.info(f"05_static: densification over at step {step + 1}: pruned {pruned} Gaussians holding "
                         f"{100 * cfg.prune_blend_share:g} % of the blending weight, {len(model)} left")
        timer.lap("densify")

        now = time.perf_counter()
        wall += now - t_last
        psnr = masked_psnr(pred, gt, wk)
        curves["step"].append(step + 1)
        curves["wall"].append(round(wall, 4))
        curves["loss"].append(float(loss.detach()))
        curves["psnr"].append(psnr)
        recent = (recent + [psnr])[-20:]
        done = step + 1
        if cfg.eval_every > 0 and data.holdout and (done % cfg.eval_every == 0 or done == total):
            curves["eval_step"].append(done)
            curves["eval_wall"].append(round(wall, 4))
            curves["eval_psnr"].append(_holdout_psnr(model, data, deg, eval_background(cfg.background),
                                                     eval_frames, poses))
            curves["eval_gaussians"].append(len(model))
            if growth_stopped is None and done < strategy.refine_stop_iter:
                growth_stopped = growth_end(cfg, curves["eval_step"], curves["eval_psnr"], strategy.refine_start_iter)
                if growth_stopped is not None:
                    strategy.refine_stop_iter = growth_stopped + 1
                    if log:
                        log.info(f"05_static: growth ends at step {done} with {len(model)} Gaussians: the best "
                                 f"held-out PSNR ({max(curves['eval_psnr']):.2f} dB) rose less than "
                                 f"{cfg.growth_gain_db} dB over {cfg.growth_window} evaluations")
            if early_stop_due(cfg, curves["eval_step"], curves["eval_psnr"]):
                stopped_early = done
                if log:
                    log.info(f"05_static: early stop at step {done} of {total}: held-out PSNR "
                             f"{curves['eval_psnr'][-1]:.2f} dB, best {max(curves['eval_psnr']):.2f} dB, "
                             f"no gain of {cfg.early_stop_delta} dB in {cfg.early_stop_patience} evaluations")
                break
        if preview is not None and cfg.preview_after_s > 0 and wall >= cfg.preview_after_s and done < end:
            held = [p for p in curves["eval_psnr"] if math.isfinite(p)]
            preview(model, poses, {"step": done, "planned_steps": total, "seconds": round(wall, 1),
                                   "gaussians": len(model), "heldout_psnr": held[-1] if held else None,
                                   "train_psnr": float(np.mean(recent))})
            preview = None
        if hasattr(bar, "set_postfix") and (done % 10 == 0 or done == end):
            bar.set_postfix(loss=f"{curves['loss'][-1]:.4f}", psnr=f"{np.mean(recent):.2f}", n=len(model))
        if checkpoint is not None and checkpoint.due(done) and done < total:
            checkpoint.save(_state(model, optimizers, sstate, curves, wall, poses), done)
        t_last = time.perf_counter()
    if log and timer.steps:
        log.info(f"05_static: ms per step {timer.summary()}")
    steps = stopped_early if stopped_early is not None else end
    return TrainResult(model, steps, wall, curves, resumed, timer.ms_per_step(), total, n_views,
                       strategy.refine_every, stopped_early, int(sstate.get("relocated", 0)), poses,
                       growth_stopped, int(sstate.get("significance_pruned", 0)))
