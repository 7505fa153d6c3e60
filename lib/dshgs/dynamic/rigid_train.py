"""The rigid movers' side of a stage-06 training step (gaussians4d/rigid.py): the layer, its
two optimisers and its densification, in one object the training loop (train.py) steps.

    rt = RigidTraining(layer, cfg, scene, ids, extent, refine_stop, device)
    loss = loss + rt.smoothness_loss(i)        # frame i's pose track term
    loss.backward(); rt.step(render, i, step)   # Adam on the Gaussians, per-row Adam on the poses, densify
    layer = rt.finish()                         # the trained layer, pruned, on the CPU
"""
from __future__ import annotations

import torch
from torch import Tensor

from ..gaussians.strategy import NEVER
from ..gaussians4d.densify import RigidStrategy, RowGradient
from ..gaussians4d.rigid import RigidLayer
from ..train.visible_adam import VisibleAdam
from .config import DynamicConfig
from .training_views import DynamicScene


def rigid_optimizers(rigid: RigidLayer, cfg: DynamicConfig, extent: float) -> tuple:
    """(Adam over the rigid Gaussians, VisibleAdam over the pose corrections). Why the poses
    apart: a frame's pose has a gradient only on the steps that render that frame, and a
    dense Adam step goes on moving it on its momentum in between (from the ground-truth
    track of the synth rigidbox cart, 1200 steps: 2.6 deg and 3 % of the path off); stepping
    only the rows of the frame rendered (and of its smoothness term) moves it only on its
    own evidence."""
    lrs = {"means": cfg.lr_means * extent, "log_scales": cfg.lr_scales, "quats": cfg.lr_quats,
           "opacity_logits": cfg.lr_opacity, "sh": cfg.lr_sh, "dc_time": cfg.lr_sh}
    rigid.requires_grad_(True)
    gauss = torch.optim.Adam([{"params": [rigid.params[k]], "lr": lr, "name": k} for k, lr in lrs.items()],
                             eps=1e-15)
    poses = VisibleAdam([{"params": [rigid.params["pose_rot"]], "lr": cfg.rigid_lr_rot, "name": "pose_rot"},
                         {"params": [rigid.params["pose_trans"]], "lr": cfg.rigid_lr_trans * extent,
                          "name": "pose_trans"}], eps=1e-15)
    return gauss, poses


def rigid_strategy(cfg: DynamicConfig, rigid: RigidLayer, scene: DynamicScene, ids: list[int],
                   refine_stop: int) -> RigidStrategy:
    """The rigid movers' densification: 06's rules, capped at rigid_gaussians_per_pixel per
    rigid pixel of the training frames (at least the initial count, at most max_gaussians)."""
    px = int((scene.rigid_labels[ids] > 0).sum()) if scene.rigid_labels is not None else 0
    cap = min(max(len(rigid), round(cfg.rigid_gaussians_per_pixel * px)), cfg.max_gaussians)
    return RigidStrategy(prune_opa=cfg.prune_opacity, grow_grad2d=cfg.grad2d, grow_scale3d=cfg.grow_scale3d,
                         prune_scale3d=cfg.prune_scale3d, refine_start_iter=cfg.refine_start,
                         refine_stop_iter=refine_stop, reset_every=NEVER, refine_every=cfg.refine_every,
                         cap_max=cap, generator=torch.Generator().manual_seed(cfg.seed + 1))


class RigidTraining:
    def __init__(self, rigid: RigidLayer, cfg: DynamicConfig, scene: DynamicScene, ids: list[int],
                 extent: float, refine_stop: int, device):
        self.cfg = cfg
        self.layer = rigid.to(device)
        self.opt, self.pose_opt = rigid_optimizers(self.layer, cfg, extent)
        self.strategy = rigid_strategy(cfg, self.layer, scene, ids, refine_stop)
        self.state = self.strategy.initialize_state(scene_scale=extent)
        self.size = (scene.width, scene.height)

    def smoothness_loss(self, i: int) -> Tensor:
        """rigid_smooth x the pose corrections' squared second differences around frame i."""
        return self.cfg.rigid_smooth * self.layer.smoothness(i)

    def step(self, r: dict, i: int, step: int) -> None:
        """After backward: step the Gaussians and frame i's pose rows, then the densification
        on the rigid rows of the render `r` (render_dynamic's, the 4D slice's rows first)."""
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)
        self.pose_opt.step(self.layer.pose_rows(i))
        self.pose_opt.zero_grad(set_to_none=True)
        rows, m = self.layer.rows(), len(r["index"])
        self.strategy.step_post_backward(rows, self.opt, self.state, step, {
            "means2d": RowGradient(r["means2d"], m, m + len(r["rigid_index"])), "radii": r["rigid_radii"][None],
            "index": r["rigid_index"], "width": self.size[0], "height": self.size[1], "n_cameras": 1})
        self.layer.set_rows(rows)

    def state_dict(self) -> dict:
        """What a checkpoint needs to resume: the layer, both optimisers, the densification."""
        return {"layer": self.layer.state_dict(), "opt": self.opt.state_dict(),
                "pose_opt": self.pose_opt.state_dict(),
                "strategy": {k: (v.cpu() if isinstance(v, Tensor) else v) for k, v in self.state.items()},
                "split_rng": self.strategy.generator.get_state()}

    def load_state_dict(self, d: dict) -> None:
        """A checkpoint's state (its layer was this object's start: RigidLayer.from_state_dict)."""
        dev = self.layer.device
        self.opt.load_state_dict(d["opt"])
        self.pose_opt.load_state_dict(d["pose_opt"])
        self.state = {k: (v.to(dev) if isinstance(v, Tensor) else v) for k, v in d["strategy"].items()}
        self.strategy.generator.set_state(d["split_rng"])

    def finish(self) -> tuple[RigidLayer, int]:
        """(the trained layer on the CPU, without the Gaussians under prune_opacity; how many
        were pruned)."""
        layer = self.layer.requires_grad_(False)
        keep = torch.sigmoid(layer.params["opacity_logits"]) >= self.cfg.prune_opacity
        layer.keep_rows(keep)
        return layer.to("cpu"), int((~keep).sum())
