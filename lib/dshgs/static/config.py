"""Stage 05's params, typed (defaults, one-line docs, ranges): the one place they are written.
The stage's PARAMS, its param check and the README table are derived from this. Imports
nothing heavy: the stage module loads it for every CLI command.

cpu profile defaults (small and fast); the paper profile in pipeline.yaml raises
iterations to 10000 (30000 for street scenes) and sh_degree to 3.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..params import param

BACKGROUNDS = ("random", "black", "white")


@dataclass
class StaticConfig:
    iterations: int = param(4000, "training steps (one frame each); the most when `steps_per_frame` > 0", lo=1)
    ssim_lambda: float = param(0.2, "weight of the D-SSIM term", lo=0, hi=1)
    sh_degree: int = param(1, "highest SH degree (paper profile 3)", lo=0, hi=3)
    sh_increase_every: int = param(250, "raise the SH degree in use every this many steps (3DGS: 1000)", lo=1)
    extent: float = param(1.0, "scene radius in normalised units: scales the means' learning rate and the "
                          "clone/split/prune size thresholds", lo=0, lo_open=True)
    init_opacity: float = param(0.1, "initial opacity", lo=0, hi=1, lo_open=True, hi_open=True)
    random_init: int = param(0, "random grey points added to the SfM ones (uniform in [-1,1]^3)", lo=0)
    densify_start: int = param(100, "clones/splits/prunes after this step (3DGS: 500)", lo=0)
    densify_stop: int = param(4000, "last step that clones/splits/prunes, at most (3DGS: 15000)", lo=0)
    densify_until: float = param(0.67, "densification ends at this fraction of the planned steps, or at "
                                 "densify_stop if that comes first (3DGS: 0.5)", lo=0, hi=1)
    densify_every: int = param(100, "steps between densifications (3DGS: 100), at least `densify_epochs` "
                               "epochs", lo=1)
    densify_epochs: float = param(1.0, "densify at most once per this many epochs (passes over the training "
                                  "frames): each decision then weighs every view, and the number of rounds "
                                  "follows the steps per frame, not the frame rate (0 = `densify_every` "
                                  "alone)", lo=0)
    densify_grad: float = param(0.0002, "mean screen-space gradient (NDC units) above which a Gaussian is "
                                "cloned (small) or split (large)", lo=0, lo_open=True)
    opacity_reset_every: int = param(0, "opacity reset period (0 = never; 3DGS: 3000, too long for cpu runs)", lo=0)
    prune_opacity: float = param(0.005, "prune Gaussians below this opacity", lo=0, hi=1)
    max_gaussians: int = param(120000, "hard cap on the number of Gaussians (also caps the initial points)", lo=1)
    relocate_at_cap: float = param(0.05, "at the cap, each densification may retire up to this fraction of the "
                                   "Gaussians, the least opaque, for those that want to grow (3DGS-MCMC's "
                                   "relocation; 0 = growth stops at the cap)", lo=0, hi=1)
    background: str = param("random", "training background: `random` (a uniform random colour per step: the "
                            "model cannot use the background to explain pixels), `black`, `white`; renders "
                            "use black (white for `white`)", choices=BACKGROUNDS)
    seed: int = param(0, "seeds the initial subsampling, the frame order, backgrounds and splits")
    eval_every: int = param(100, "held-out PSNR for the curves every this many steps (0 = off)", lo=0)
    eval_frames: int = param(8, "the curves' held-out PSNR renders at most this many held-out frames, evenly "
                             "spread (0 = all; metrics.json's held-out PSNR uses every one)", lo=0)
    steps_per_frame: float = param(100.0, "> 0: clamp(steps_per_frame x training views, min_iterations, "
                                   "iterations) steps, a view being a frame unless frames share one camera (a "
                                   "fixed camera is one view); 0: exactly `iterations` (metrics.json "
                                   "`planned_steps`, `training_views`)", lo=0)
    min_iterations: int = param(1500, "the fewest steps under steps_per_frame, and the first step an early stop "
                                "may end at", lo=1)
    early_stop_patience: int = param(0, "> 0: stop once this many held-out evaluations in a row have not beaten "
                                     "the best by `early_stop_delta` dB (0 = off; needs held-out frames)", lo=0)
    early_stop_delta: float = param(0.05, "the gain (dB) an evaluation must bring to count as an improvement", lo=0)
    growth_gain_db: float = param(0.0, "> 0: densification ends once the best held-out PSNR rose by less than this "
                                  "over the last `growth_window` evaluations: the model stops growing when more "
                                  "Gaussians no longer buy held-out quality, so its size follows the scene, not "
                                  "`max_gaussians` (0 = grow on schedule; needs held-out frames)", lo=0)
    prune_blend_share: float = param(0.0, "when densification ends, drop the Gaussians of least blending weight "
                                     "over the training views' static pixels that together make at most this "
                                     "share of it (gaussians/significance.py; LightGaussian); the rest of the "
                                     "steps fine-tune the smaller model (0 = off)", lo=0, hi=0.5)
    growth_window: int = param(3, "evaluations (`eval_every` steps each) the growth rule looks back over", lo=1)
    holdout_every: int = param(8, "hold out one frame in this many (index % this == this // 2, never the first or "
                               "last frame; train/holdout.py says why) (0 = none)", lo=0)
    mask_dilate_px: int = param(2, "grow the dynamic masks by this many pixels (full size) before excluding them",
                                lo=0)
    coarse_fraction: float = param(0.0, "coarse to fine: the first this fraction of the steps train at half the "
                                   "training size (a quarter of the pixels; 0 = off)", lo=0, hi=1, hi_open=True)
    render_scale: float = param(1.0, "train at this fraction of the frame size (renders are always at the "
                                "frame size)", lo=0, hi=1, lo_open=True)
    pose_opt: bool = param(True, "refine every training camera's pose with the Gaussians (a 6-dof delta per "
                           "camera, gsplat's pose_opt); held-out and interpolated cameras are then fitted to the "
                           "frozen model (`pose_fit_steps`); 05 writes the refined cameras.json that 06 and the "
                           "export use")
    pose_lr: float = param(1e-4, "Adam learning rate of the pose deltas (radians / normalised scene units per "
                           "step; gsplat 1e-5 over 30k steps), decaying to a tenth at the end; each step moves "
                           "only the camera it rendered", lo=0)
    pose_weight_decay: float = param(1e-6, "weight decay of the pose deltas (gsplat's pose_opt_reg)", lo=0)
    pose_fit_steps: int = param(40, "Adam steps that fit each camera 05 did not train on (held out, or an "
                                "interpolated pose) to the frozen model, on its static pixels (0 = off)", lo=0)
    pose_fit_lr: float = param(1e-3, "learning rate of that fit (with pose_fit_steps it bounds how far a camera "
                               "may move: a refinement, not a relocalisation)", lo=0, lo_open=True)
    polish_steps: int = param(20, "after the held-out metrics are taken, this many steps per held-out frame, each "
                              "with a trained frame beside it, so that the delivered render of those frames is "
                              "trained too (polish.py; metrics.json keeps the held-out numbers from before; "
                              "0 = off)", lo=0)
    polish_worst: float = param(0.1, "... and as many steps for this fraction of the trained frames, those the "
                                "model fits worst (lowest static PSNR after training: the clip's ends, content "
                                "few frames see; 0 = held-out frames only)", lo=0, hi=1)
    preview_after_s: float = param(60.0, "after this many seconds of training, write a preview (renders of "
                                   "`preview_frames` frames, preview.json) into the running stage's folder for "
                                   "`dshgs status` to list; the final outputs replace it (0 = off; train/preview.py)",
                                   lo=0)
    preview_frames: int = param(4, "frames in the preview, evenly spread over the clip", lo=1)
    checkpoint_every: int = param(500, "steps between resumable checkpoints (0 = off; the runner reads it)", lo=0)
