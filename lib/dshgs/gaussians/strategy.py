"""Densification, one engine for the 3D and the 4D Gaussians: gsplat's DefaultStrategy
(= the 3DGS adaptive density control), with its names.

Usage (per training step):
    strategy.step_pre_backward(params, optimizers, state, step, meta)   # retains means2d grad
    loss.backward()
    strategy.step_post_backward(params, optimizers, state, step, meta)

`params` is a ParameterDict or dict with at least "means" [N,3], the log-scales, the
opacity logits (names: LOG_SCALES, OPACITIES) and what `split_children` reads; every other
entry (SH, 4D extras, ...) is carried along row by row. `optimizers`: a dict of one Adam per
parameter, or one Adam with a named group per parameter (gaussians/surgery.py); their
moments are edited in step (gaussians/ops.py). Statistics come from the gradient of
meta["means2d"] that the loss produced, so a masked loss (e.g. static pixels only)
automatically feeds only those pixels; an optional meta["grad_weight"] [C,N] (or [N])
further weights each Gaussian's contribution to the running averages (0 = this view does
not count for it), and an optional meta["index"] [M] says which rows of the model a render
of a subset drew (the 4D Gaussians sliced at a time: the first M entries of means2d).

What a kind of Gaussian changes is small: its parameter names, how a split samples the two
children (`split_children`) and what else is pruned (`prune_mask`); gaussians4d/densify.py's
Strategy4D is the 4D one. The schedule (`refines_at`), the statistics, the growth rule with
its cap and the surgery are written here once.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from ..errors import DshgsError
from ..raster.projection import quat_to_rotmat
from .ops import duplicate, normal, remove, reset_opacity, split

NEVER = 1 << 62  # a period no run reaches (reset_every: no opacity reset)
STATISTICS = ("grad2d", "count", "radii")


@dataclass
class DefaultStrategy:
    prune_opa: float = 0.005          # prune opacity below this
    grow_grad2d: float = 2e-4         # densify where the mean screen-space grad exceeds this
    grow_scale3d: float = 0.01        # clone if max scale <= this * scene_scale, else split
    prune_scale3d: float = 0.1        # prune if max scale > this * scene_scale (after reset)
    prune_scale2d: float = 0.15       # prune if screen radius > this * image size (after reset)
    refine_start_iter: int = 500      # refine after this step ...
    refine_stop_iter: int = 15_000    # ... and before this one
    reset_every: int = 3000           # opacity reset period
    refine_every: int = 100
    cap_max: int = 1_000_000          # hard cap on the number of Gaussians
    split_factor: float = 1.6         # split children get scale / 1.6 (3DGS)
    relocate_frac: float = 0.0        # at the cap: retire up to this fraction of N, the least
                                      # opaque, to make room for the Gaussians that want to grow
    generator: torch.Generator | None = None  # draws the split samples (None: torch's global RNG)
    key_for_gradient: str = "means2d"
    verbose: bool = False

    LOG_SCALES: ClassVar[str] = "scales"       # [N,>=3] log standard deviations, xyz first
    OPACITIES: ClassVar[str] = "opacities"     # [N] opacity logits

    def __post_init__(self) -> None:
        if self.refine_every < 1 or self.reset_every < 1:
            raise DshgsError(f"densification: refine_every ({self.refine_every}) and reset_every "
                             f"({self.reset_every}) must be at least 1")

    def initialize_state(self, scene_scale: float = 1.0) -> dict[str, Any]:
        return {"grad2d": None, "count": None, "radii": None, "scene_scale": float(scene_scale),
                "relocated": 0}

    # -- hooks ---------------------------------------------------------------------
    def step_pre_backward(self, params, optimizers, state, step: int, info: dict) -> None:
        m2 = info[self.key_for_gradient]
        if m2.requires_grad:
            m2.retain_grad()

    def refines_at(self, step: int) -> bool:
        """Whether step `step` clones/splits/prunes: after refine_start_iter, before
        refine_stop_iter, every refine_every steps (3DGS and gsplat's rule; a run's log and
        tests count it)."""
        return self.refine_start_iter < step < self.refine_stop_iter and step % self.refine_every == 0

    @torch.no_grad()
    def step_post_backward(self, params, optimizers, state, step: int, info: dict) -> dict:
        """Update statistics; refine/prune/reset on schedule. Returns counts of what it did."""
        done = {"cloned": 0, "split": 0, "pruned": 0, "relocated": 0, "capped": False, "reset": False}
        if step >= self.refine_stop_iter:
            return done
        self._update_state(params, state, info)
        if self.refines_at(step):
            done.update(self.refine(params, optimizers, state, step))
        if step % self.reset_every == 0 and step > 0:
            reset_opacity(params, optimizers, value=self.prune_opa * 2.0, key=self.OPACITIES)
            done["reset"] = True
        if self.verbose and (done["cloned"] or done["split"] or done["pruned"]):
            print(f"step {step}: +{done['cloned']} cloned, +{done['split']} split, "
                  f"-{done['pruned']} pruned, now {len(params['means'])}")
        return done

    @torch.no_grad()
    def refine(self, params, optimizers, state, step: int) -> dict:
        """Grow (clone, split) then prune, and restart the statistics. Returns the counts and
        "capped": the cap left out some of the Gaussians that wanted to grow."""
        cloned, n_split, relocated, capped = self._grow(params, optimizers, state)
        state["relocated"] = state.get("relocated", 0) + relocated
        is_prune = self.prune_mask(params, state, step)
        pruned = int(is_prune.sum())
        if pruned:
            remove(params, optimizers, state, is_prune)
        for k in STATISTICS:
            state[k].zero_()
        return {"cloned": cloned, "split": n_split, "pruned": pruned, "relocated": relocated,
                "capped": capped}

    # -- what a kind of Gaussian may change ------------------------------------------
    def opacity(self, params) -> Tensor:
        return torch.sigmoid(params[self.OPACITIES].flatten())

    def spatial_scale(self, params) -> Tensor:
        """[N] the largest spatial standard deviation of each Gaussian."""
        return torch.exp(params[self.LOG_SCALES][:, :3]).max(-1).values

    def split_children(self, params, sel: Tensor) -> dict[str, Tensor]:
        """The rows of the two children of each Gaussian `sel` (ops.split): two samples of
        its 3D distribution, every scale / split_factor."""
        scales = torch.exp(params["scales"].data[sel])
        R = quat_to_rotmat(params["quats"].data[sel])
        noise = normal((2, len(sel), 3), self.generator, scales)
        samples = torch.einsum("nij,nj,bnj->bni", R, scales, noise)  # [2,S,3]
        return {"means": (params["means"].data[sel] + samples).reshape(-1, 3),
                "scales": torch.log(scales / self.split_factor).repeat(2, 1)}

    def prune_mask(self, params, state, step: int) -> Tensor:
        """bool [N]: too transparent; and once an opacity reset has passed (3DGS), too large
        in the scene or on screen."""
        is_prune = self.opacity(params) < self.prune_opa
        if step > self.reset_every:
            big3d = self.spatial_scale(params) > self.prune_scale3d * state["scene_scale"]
            big2d = state["radii"] > self.prune_scale2d
            is_prune |= big3d | big2d
        return is_prune

    # -- internals -----------------------------------------------------------------
    def _update_state(self, params, state, info) -> None:
        n = len(params["means"])
        dev = params["means"].device
        for k in STATISTICS:  # (re)started whenever the rows changed under them
            if state[k] is None or len(state[k]) != n:
                state[k] = torch.zeros(n, device=dev)
        m2 = info[self.key_for_gradient]
        if m2 is None or m2.grad is None:
            return
        radii = info["radii"]  # [C,M,2]
        grads = m2.grad[:, :radii.shape[1]].detach().clone()  # [C,M,2]
        C = info["n_cameras"]
        # pixel -> normalised device units, as gsplat/3DGS (grad thresholds assume NDC)
        grads[..., 0] *= info["width"] / 2.0 * C
        grads[..., 1] *= info["height"] / 2.0 * C
        sel = (radii > 0).all(-1)  # [C,M]
        weight = info.get("grad_weight")
        w = torch.ones(sel.shape, device=dev) if weight is None else \
            torch.as_tensor(weight, dtype=torch.float32, device=dev).expand(sel.shape)
        w = w * sel
        grad2d, count = (grads.norm(dim=-1) * w).sum(0), w.sum(0)
        r = (radii.max(-1).values.float() / float(max(info["width"], info["height"])))
        r = torch.where(sel, r, torch.zeros_like(r)).max(0).values
        index = info.get("index")
        if index is None:
            state["grad2d"] += grad2d
            state["count"] += count
            state["radii"] = torch.maximum(state["radii"], r)
        else:  # a render of the rows `index` (each once)
            state["grad2d"].index_add_(0, index, grad2d)
            state["count"].index_add_(0, index, count)
            state["radii"][index] = torch.maximum(state["radii"][index], r)

    def _grow(self, params, optimizers, state) -> tuple[int, int, int, bool]:
        grads = state["grad2d"] / state["count"].clamp_min(1)
        is_high = grads > self.grow_grad2d
        is_small = self.spatial_scale(params) <= self.grow_scale3d * state["scene_scale"]
        is_dupli = is_high & is_small
        is_split = is_high & ~is_small
        n = len(params["means"])
        room = max(0, self.cap_max - n)
        want, relocated = int(is_dupli.sum() + is_split.sum()), 0
        if want > room and self.relocate_frac > 0:
            # Without this, a model at its cap stops adapting: the error that is left can no
            # longer get new Gaussians. Like 3DGS-MCMC's relocation, the least opaque ones
            # (which contribute least to any pixel) are retired for those that want to grow.
            free = min(want - room, int(self.relocate_frac * n))
            if free > 0:
                cand = is_dupli | is_split
                opa = self.opacity(params).masked_fill(cand, float("inf"))
                retire = torch.zeros_like(cand)
                retire[torch.topk(opa, free, largest=False).indices] = True
                retire &= ~cand  # never a Gaussian that wants to grow
                remove(params, optimizers, state, retire)
                keep = ~retire
                grads, is_dupli, is_split = grads[keep], is_dupli[keep], is_split[keep]
                n = len(params["means"])
                room = max(0, self.cap_max - n)
                relocated = int(retire.sum())
        # a split adds one net Gaussian (two children replace the parent), a clone adds one
        capped = int(is_dupli.sum() + is_split.sum()) > room
        if capped:  # the largest gradients grow
            cand = is_dupli | is_split
            keep = torch.zeros_like(cand)
            if room > 0:
                score = torch.where(cand, grads, torch.full_like(grads, -1.0))
                keep[torch.topk(score, room).indices] = True
            is_dupli &= keep
            is_split &= keep
        n_dupli, n_split = int(is_dupli.sum()), int(is_split.sum())
        if n_dupli:
            duplicate(params, optimizers, state, is_dupli)
        if n_split:
            is_split = torch.cat([is_split, torch.zeros(n_dupli, dtype=torch.bool,
                                                        device=is_split.device)])
            children = self.split_children(params, torch.where(is_split)[0])
            split(params, optimizers, state, is_split, children)
        return n_dupli, n_split, relocated, capped
