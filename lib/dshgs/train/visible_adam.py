"""Adam over the Gaussians a step rendered, and only those (gsplat's SelectiveAdam rule).

    opt = VisibleAdam([{"params": [p], "lr": 1e-3, "name": "means"}, ...], eps=1e-15)
    loss.backward(); opt.step(rows)     # rows: long [M], the rows of every parameter to update

Why: one training frame renders a small part of a long clip's 4D model (the Gaussians whose
marginal p(t) passes the cull and that land in the view), yet a dense Adam step reads and
writes every row's parameter and both moments: a cost per step that grows with the clip.
Here the rows given are updated exactly as torch's Adam would update them (same moments,
same bias correction by the group's step count, which counts every step, as gsplat's does);
every other row, its parameter and its moments, is left as it is (not decayed). `rows=None`
is the dense step. The state keys are torch Adam's (`step`, `exp_avg`, `exp_avg_sq`), so the
densification's optimiser surgery (gaussians/surgery.py) and checkpoints work unchanged.
"""
from __future__ import annotations

import torch
from torch import Tensor


class VisibleAdam(torch.optim.Optimizer):
    def __init__(self, params, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        super().__init__(params, {"lr": lr, "betas": betas, "eps": eps})

    @torch.no_grad()
    def step(self, rows: Tensor | None = None, closure=None):  # noqa: D102 (see the module)
        for group in self.param_groups:
            b1, b2 = group["betas"]
            lr, eps = group["lr"], group["eps"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                st = self.state[p]
                if not st:
                    st["step"] = torch.zeros((), dtype=torch.float32)
                    st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                st["step"] += 1
                n = float(st["step"])
                bc1, bc2_sqrt = 1.0 - b1 ** n, (1.0 - b2 ** n) ** 0.5
                if rows is None:
                    g, m, v = p.grad, st["exp_avg"], st["exp_avg_sq"]
                    m.lerp_(g, 1.0 - b1)
                    v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
                    p.addcdiv_(m, (v.sqrt() / bc2_sqrt).add_(eps), value=-lr / bc1)
                    continue
                g = p.grad.index_select(0, rows)
                m = st["exp_avg"].index_select(0, rows).lerp_(g, 1.0 - b1)
                v = st["exp_avg_sq"].index_select(0, rows).mul_(b2).addcmul_(g, g, value=1.0 - b2)
                st["exp_avg"].index_copy_(0, rows, m)
                st["exp_avg_sq"].index_copy_(0, rows, v)
                p.index_add_(0, rows, m.div_((v.sqrt_() / bc2_sqrt).add_(eps)).mul_(-lr / bc1))
        return None
