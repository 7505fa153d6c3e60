"""Densification: gsplat's DefaultStrategy (= the 3DGS adaptive density control).

Usage (per training step):
    strategy.step_pre_backward(params, optimizers, state, step, meta)   # retains means2d grad
    loss.backward()
    strategy.step_post_backward(params, optimizers, state, step, meta)

`params` is a ParameterDict with at least "means" [N,3], "scales" [N,3] (log), "quats"
[N,4] and "opacities" [N] (logits); every other entry (SH, 4D extras, ...) is carried
along row by row. `optimizers` maps each name to its Adam, whose moments are edited in
step. Statistics come from the gradient of meta["means2d"] that the loss produced, so a
masked loss (e.g. static pixels only) automatically feeds only those pixels; an optional
meta["grad_weight"] [C,N] (or [N]) further weights each Gaussian's contribution to the
running averages (0 = this view does not count for it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import Tensor

from ..raster.projection import quat_to_rotmat
from .surgery import swap_param


@dataclass
class DefaultStrategy:
    prune_opa: float = 0.005          # prune opacity below this
    grow_grad2d: float = 2e-4         # densify where the mean screen-space grad exceeds this
    grow_scale3d: float = 0.01        # clone if max scale <= this * scene_scale, else split
    prune_scale3d: float = 0.1        # prune if max scale > this * scene_scale (after reset)
    prune_scale2d: float = 0.15       # prune if screen radius > this * image size (after reset)
    refine_start_iter: int = 500
    refine_stop_iter: int = 15_000
    reset_every: int = 3000           # opacity reset period
    refine_every: int = 100
    cap_max: int = 1_000_000          # hard cap on the number of Gaussians
    split_factor: float = 1.6         # split children get scale / 1.6 (3DGS)
    relocate_frac: float = 0.0        # at the cap: retire up to this fraction of N, the least
                                      # opaque, to make room for the Gaussians that want to grow
    key_for_gradient: str = "means2d"
    verbose: bool = False

    def initialize_state(self, scene_scale: float = 1.0) -> dict[str, Any]:
        return {"grad2d": None, "count": None, "radii": None, "scene_scale": float(scene_scale),
                "relocated": 0}

    # -- hooks ---------------------------------------------------------------------
    def step_pre_backward(self, params, optimizers, state, step: int, info: dict) -> None:
        m2 = info[self.key_for_gradient]
        if m2.requires_grad:
            m2.retain_grad()

    def refines_at(self, step: int) -> bool:
        """Whether step `step` clones/splits/prunes (the schedule; a run's log and tests count it)."""
        return self.refine_start_iter < step < self.refine_stop_iter and step % self.refine_every == 0

    @torch.no_grad()
    def step_post_backward(self, params, optimizers, state, step: int, info: dict) -> dict:
        """Update statistics; refine/prune/reset on schedule. Returns counts of what it did."""
        done = {"cloned": 0, "split": 0, "pruned": 0, "relocated": 0, "reset": False}
        if step >= self.refine_stop_iter:
            return done
        self._update_state(params, state, info)
        if self.refines_at(step):
            done["cloned"], done["split"], done["relocated"] = self._grow(params, optimizers, state, step)
            state["relocated"] = state.get("relocated", 0) + done["relocated"]
            done["pruned"] = self._prune(params, optimizers, state, step)
            for k in ("grad2d", "count", "radii"):
                state[k].zero_()
        if step % self.reset_every == 0 and step > 0:
            reset_opacity(params, optimizers, value=self.prune_opa * 2.0)
            done["reset"] = True
        if self.verbose and (done["cloned"] or done["split"] or done["pruned"]):
            print(f"step {step}: +{done['cloned']} cloned, +{done['split']} split, "
                  f"-{done['pruned']} pruned, now {len(params['means'])}")
        return done

    # -- internals -----------------------------------------------------------------
    def _update_state(self, params, state, info) -> None:
        m2 = info[self.key_for_gradient]
        if m2.grad is None:
            return
        grads = m2.grad.detach().clone()  # [C,N,2]
        C = info["n_cameras"]
        # pixel -> normalised device units, as gsplat/3DGS (grad thresholds assume NDC)
        grads[..., 0] *= info["width"] / 2.0 * C
        grads[..., 1] *= info["height"] / 2.0 * C
        n = len(params["means"])
        dev = grads.device
        for k in ("grad2d", "count", "radii"):
            if state[k] is None or len(state[k]) != n:
                state[k] = torch.zeros(n, device=dev)
        radii = info["radii"]
        sel = (radii > 0).all(-1)  # [C,N]
        weight = info.get("grad_weight")
        w = torch.ones(sel.shape, device=dev) if weight is None else \
            torch.as_tensor(weight, dtype=torch.float32, device=dev).expand(sel.shape)
        w = w * sel
        state["grad2d"] += (grads.norm(dim=-1) * w).sum(0)
        state["count"] += w.sum(0)
        r = (radii.max(-1).values.float() / float(max(info["width"], info["height"])))
        r = torch.where(sel, r, torch.zeros_like(r)).max(0).values
        state["radii"] = torch.maximum(state["radii"], r)

    def _grow(self, params, optimizers, state, step) -> tuple[int, int, int]:
        grads = state["grad2d"] / state["count"].clamp_min(1)
        is_high = grads > self.grow_grad2d
        is_small = torch.exp(params["scales"]).max(-1).values <= \
            self.grow_scale3d * state["scene_scale"]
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
                opa = torch.sigmoid(params["opacities"].flatten()).masked_fill(cand, float("inf"))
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
        if int(is_dupli.sum() + is_split.sum()) > room:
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
            split(params, optimizers, state, is_split, self.split_factor)
        return n_dupli, n_split, relocated

    def _prune(self, params, optimizers, state, step) -> int:
        is_prune = torch.sigmoid(params["opacities"].flatten()) < self.prune_opa
        if step > self.reset_every:
            big3d = torch.exp(params["scales"]).max(-1).values > \
                self.prune_scale3d * state["scene_scale"]
            big2d = state["radii"] > self.prune_scale2d
            is_prune |= big3d | big2d
        n = int(is_prune.sum())
        if n:
            remove(params, optimizers, state, is_prune)
        return n


# -- parameter surgery (params, Adam moments and running state kept in step) -----------
def _update(params, optimizers, param_fn: Callable[[str, Tensor], Tensor],
            moment_fn: Callable[[str, Tensor], Tensor]) -> None:
    for name in list(params.keys()):
        new = torch.nn.Parameter(param_fn(name, params[name].data),
                                 requires_grad=params[name].requires_grad)
        opt = optimizers.get(name) if optimizers else None
        if opt is not None:
            for group in opt.param_groups:
                swap_param(opt, group, new, moment_fn)
        params[name] = new


def duplicate(params, optimizers, state, mask: Tensor) -> None:
    """Clone the selected Gaussians (same parameters; fresh Adam moments)."""
    sel = torch.where(mask)[0]
    _update(params, optimizers, lambda _, p: torch.cat([p, p[sel]]),
            lambda _, v: torch.cat([v, torch.zeros((len(sel), *v.shape[1:]), dtype=v.dtype,
                                                   device=v.device)]))
    for k, v in state.items():
        if isinstance(v, Tensor):
            state[k] = torch.cat([v, v[sel]])


def split(params, optimizers, state, mask: Tensor, factor: float = 1.6,
          generator: torch.Generator | None = None) -> None:
    """Replace each selected Gaussian by two, sampled from it, with scales / factor."""
    sel = torch.where(mask)[0]
    rest = torch.where(~mask)[0]
    scales = torch.exp(params["scales"].data[sel])
    R = quat_to_rotmat(params["quats"].data[sel])
    noise = torch.randn(2, len(sel), 3, generator=generator, dtype=scales.dtype,
                        device=scales.device)
    samples = torch.einsum("nij,nj,bnj->bni", R, scales, noise)  # [2,S,3]

    def param_fn(name: str, p: Tensor) -> Tensor:
        if name == "means":
            new = (p[sel] + samples).reshape(-1, 3)
        elif name == "scales":
            new = torch.log(scales / factor).repeat(2, 1)
        else:
            new = p[sel].repeat((2,) + (1,) * (p.dim() - 1))
        return torch.cat([p[rest], new])

    _update(params, optimizers, param_fn,
            lambda _, v: torch.cat([v[rest], torch.zeros((2 * len(sel), *v.shape[1:]),
                                                         dtype=v.dtype, device=v.device)]))
    for k, v in state.items():
        if isinstance(v, Tensor):
            state[k] = torch.cat([v[rest], v[sel].repeat((2,) + (1,) * (v.dim() - 1))])


def remove(params, optimizers, state, mask: Tensor) -> None:
    keep = torch.where(~mask)[0]
    _update(params, optimizers, lambda _, p: p[keep], lambda _, v: v[keep])
    for k, v in state.items():
        if isinstance(v, Tensor):
            state[k] = v[keep]


def reset_opacity(params, optimizers, value: float) -> None:
    """Clamp opacities to at most `value` (3DGS opacity reset); zero their Adam moments."""
    logit = math.log(value / (1 - value))
    _update(params, optimizers,
            lambda name, p: torch.clamp_max(p, logit) if name == "opacities" else p,
            lambda key, v: v)
    opt = optimizers.get("opacities") if optimizers else None
    if opt is not None:
        for st in opt.state.values():
            for key, v in st.items():
                if key != "step" and isinstance(v, Tensor) and v.dim() > 0:
                    v.zero_()
