"""Stage 06's params, typed (defaults, one-line docs, ranges): the one place they are written.
The stage's PARAMS, its param check and the README table are derived from this. Imports
nothing heavy: the stage module loads it for every CLI command."""
from __future__ import annotations

from dataclasses import dataclass

from ..params import param

MODES = ("hybrid", "all4d")
COMPOSITES = ("alpha", "joint")


@dataclass
class DynamicConfig:
    mode: str = param("hybrid", "`hybrid` (frozen static + 4D) or `all4d` (plain 4DGS baseline)", choices=MODES)
    composite: str = param("alpha", "`alpha` (Eq. 7) or `joint` (one depth-sorted rasterization of both layers)",
                           choices=COMPOSITES)
    iterations: int = param(4500, "training steps; the most when `steps_per_frame` > 0 (paper profile: exactly "
                            "10000)", lo=1)
    steps_per_frame: float = param(60.0, "> 0: clamp(steps_per_frame x training frames, min_iterations, "
                                   "iterations) steps; 0: exactly `iterations` (metrics.json `planned_steps`)", lo=0)
    min_iterations: int = param(1200, "the fewest steps under steps_per_frame", lo=1)
    ssim_lambda: float = param(0.2, "D-SSIM weight", lo=0, hi=1)
    bg_weight: float = param(0.05, "background loss weight (hybrid)", lo=0)
    bg_alpha_max: float = param(0.99, "A_dyn clamp inside the background loss", lo=0, hi=1, lo_open=True, hi_open=True)
    retrain_iters: int = param(0, "steps of the optional retraining pass (§3.2; 0 = none)", lo=0)
    retrain_bg_scale: float = param(4.0, "the retraining pass's background weight factor", lo=0)
    sh_degree: int = param(1, "SH degree", lo=0, hi=3)
    time_degree: int = param(1, "number of cosine time bands of the 4D SH (0 = plain SH)", lo=0)
    max_side: int = param(0, "train at this longer side (0 = frame size); outputs are at the frame size", lo=0)
    init_points_per_frame: int = param(300, "initial samples under each frame's mask", lo=0)
    init_pixels_per_point: float = param(4.0, "at most one initial sample per this many dynamic pixels",
                                         lo=0, lo_open=True)
    init_opacity: float = param(0.5, "initial opacity", lo=0, hi=1, lo_open=True, hi_open=True)
    init_time_std_frames: float = param(1.0, "initial temporal std in frame intervals", lo=0, lo_open=True)
    init_velocity: bool = param(True, "start each sample moving with its mask component")
    all4d_time_std: float = param(0.45, "all4d's initial temporal std (4DGS: sqrt(duration / 5))", lo=0, lo_open=True)
    visible_adam: bool = param(False, "Adam over the 4D Gaussians each step rendered only (gsplat's selective "
                               "Adam): the others and their moments wait. Off: on a 200-frame synth courtyard "
                               "(1000 steps) it cost 0.3 dB (0.6 dB on the movers) for ~1% of a step")
    lr_means: float = param(1.6e-4, "position rate (x extent), decayed log-linearly over `iterations`", lo=0)
    lr_means_final: float = param(1.6e-6, "the position rate at the last step", lo=0)
    lr_time: float = param(1.6e-3, "Adam rate of the temporal means", lo=0)
    lr_scales: float = param(5e-3, "Adam rate of the log-scales", lo=0)
    lr_quats: float = param(1e-3, "Adam rate of the rotations", lo=0)
    lr_opacity: float = param(5e-2, "Adam rate of the opacity logits", lo=0)
    lr_sh: float = param(2.5e-3, "Adam rate of the SH DC (the rest / 20)", lo=0)
    refine_start: int = param(50, "densification after this step (50: the first at step 100)", lo=0)
    refine_stop: int = param(15000, "densification ends here at the latest", lo=0)
    refine_until: float = param(0.75, "... or at this fraction of the planned steps, whichever is first",
                                lo=0, hi=1)
    refine_every: int = param(100, "steps between densifications", lo=1)
    grad2d: float = param(2e-4, "mean sliced 2D gradient that grows a Gaussian (3DGS threshold)", lo=0, lo_open=True)
    grow_scale3d: float = param(0.01, "clone below / split above this scale (x extent)", lo=0)
    prune_opacity: float = param(0.005, "prune below this opacity", lo=0, hi=1)
    prune_scale3d: float = param(0.1, "prune above this scale (x extent)", lo=0, lo_open=True)
    max_gaussians: int = param(100000, "the most 4D Gaussians whatever the error (memory and time)", lo=1)
    gaussians_per_dynamic_pixel: float = param(0.5, "... and at most this many per dynamic pixel of the training "
                                               "frames (at least the initial count): a small mover, a small layer",
                                               lo=0)
    budget_start: int = param(60000, "the first cap on 4D Gaussians (at least the initial count; the ceiling below "
                              "keeps a small mover's layer small): 20k under-fitted every DAVIS mover tried "
                              "(06 README)", lo=1)
    budget_growth: float = param(1.0, "error-driven budget: the cap grows by this factor after a refinement it "
                                 "cut short ... (1 = a fixed cap: on DAVIS horsejump-high every growth rule "
                                 "tried cost PSNR inside the masks; 1.5 is the tested rule)", lo=1)
    budget_gain_db: float = param(0.1, "... once the dynamic pixels' PSNR trend over the last refinement "
                                  "intervals is under this many dB per interval (the error stalled at this size)")
    prune_blend_share: float = param(0.0, "when densification ends, drop the 4D Gaussians of least blending "
                                     "weight over the training frames (each sliced at its time) that together "
                                     "make at most this share of it (05's significance pruning; 0 = off)",
                                     lo=0, hi=0.5)
    demote: bool = param(True, "demote time-invariant 4D Gaussians to the static layer")
    demote_at: float = param(0.75, "when to demote, as a fraction of the schedule", lo=0, hi=1)
    demote_time_scale: float = param(1.0, "temporal std (x the clip span) from which a Gaussian counts as "
                                     "time-invariant", lo=0, lo_open=True)
    demote_motion: float = param(0.5, "most motion of its sliced mean over the clip (x its spatial std) a "
                                 "demoted Gaussian may have", lo=0)
    rigid: bool = param(False, "model the objects 04 found rigid (its rigid.json) as 3D Gaussians in their own "
                        "frame on their fitted pose track, refined with them (hybrid, alpha composite); 4D "
                        "Gaussians for the dynamic rest. Off: on DAVIS car-shadow it cost 1.5 dB on the movers "
                        "against all 4D, at 2.3x the time (bench/results/rigid.md)")
    rigid_time_degree: int = param(2, "cosine bands in time of the rigid movers' colour (cos(pi k t) over the "
                                   "clip): shading that changes as an object turns under a fixed light", lo=0)
    rigid_gaussians_per_pixel: float = param(0.5, "the rigid movers' Gaussian cap per rigid pixel of the training "
                                             "frames (at least the initial count; 06's 4D rule)", lo=0)
    rigid_lr_rot: float = param(5e-4, "Adam rate of the rigid poses' rotation corrections (rad)", lo=0)
    rigid_lr_trans: float = param(1.6e-4, "Adam rate of their translation corrections (x extent)", lo=0)
    rigid_smooth: float = param(1.0, "weight of the pose corrections' squared second difference in time "
                                "(a track smoothed in time)", lo=0)
    min_dynamic_pixels: int = param(1, "fewer dynamic pixels than this in all registered frames: no training", lo=0)
    log_every: int = param(10, "curves sampling (steps)", lo=1)
    holdout_every: int = param(0, "leave one frame in this many out of training, by 05's rule (0 = train on "
                               "all); metrics.json then splits `train` / `holdout`", lo=0)
    seed: int = param(0, "init sampling, frame order, splits")
    backend: str = param("auto", "rasteriser backend (`auto`: gsplat on CUDA, else cpu)",
                         choices=("auto", "cpu", "gsplat"))
    threads: int = param(2, "torch CPU threads while the stage runs (restored after). 2: with 60k 4D Gaussians "
                         "DAVIS car-roundabout's 06 took 269 s against 312-411 s on one thread (1 suits a machine "
                         "already loaded past its cores)", lo=1)
    preview_after_s: float = param(60.0, "after this many seconds, write a preview (render, background and "
                                   "foreground of `preview_frames` frames) into the running stage's folder for "
                                   "`dshgs status` to list; the final outputs replace it (0 = off)", lo=0)
    preview_frames: int = param(4, "frames in the preview, evenly spread over the clip", lo=1)
    checkpoint_every: int = param(300, "steps between resumable checkpoints (0 = off; the runner reads it)", lo=0)