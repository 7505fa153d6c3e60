"""VisibleAdam (train/visible_adam.py) against torch's own Adam, in float64."""
from __future__ import annotations

import torch

from dshgs.gaussians.surgery import swap_param
from dshgs.train.visible_adam import VisibleAdam


def _params(seed: int):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(50, 3, generator=g, dtype=torch.float64).requires_grad_(True),
            torch.randn(50, 4, 3, generator=g, dtype=torch.float64).requires_grad_(True)]


def _grads(step: int, params):
    g = torch.Generator().manual_seed(100 + step)
    for p in params:
        p.grad = torch.randn(p.shape, generator=g, dtype=p.dtype)


def test_dense_step_is_torch_adam():
    a, b = _params(0), _params(0)
    ref = torch.optim.Adam([{"params": [p], "lr": 0.01 * (k + 1)} for k, p in enumerate(a)], eps=1e-15)
    opt = VisibleAdam([{"params": [p], "lr": 0.01 * (k + 1)} for k, p in enumerate(b)], eps=1e-15)
    for s in range(7):
        _grads(s, a), _grads(s, b)
        ref.step(), opt.step()
    for p, q in zip(a, b):
        torch.testing.assert_close(q, p, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(opt.state[q]["exp_avg_sq"], ref.state[p]["exp_avg_sq"], rtol=1e-12, atol=0)


def test_rows_step_updates_those_rows_as_adam_and_leaves_the_others_exactly():
    """Every step updates rows 0-19 only: they follow torch's Adam fed the same gradients
    (the other rows' gradients never reach them); rows 20-49 keep their values bit for bit."""
    a, b = _params(1), _params(1)
    rows = torch.arange(20)
    ref = torch.optim.Adam([{"params": [p], "lr": 0.05} for p in a], eps=1e-15)
    opt = VisibleAdam([{"params": [p], "lr": 0.05} for p in b], eps=1e-15)
    start = [p.detach().clone() for p in b]
    for s in range(5):
        _grads(s, a), _grads(s, b)
        for p in a:
            p.grad[20:] = 0.0  # what Adam sees for rows not rendered: nothing
        ref.step(), opt.step(rows)
    for p, q, q0 in zip(a, b, start):
        torch.testing.assert_close(q[:20], p[:20], rtol=1e-12, atol=1e-14)
        assert torch.equal(q[20:], q0[20:])
        assert torch.count_nonzero(opt.state[q]["exp_avg"][20:]) == 0


def test_state_follows_the_densification_surgery():
    """swap_param carries exp_avg / exp_avg_sq row by row and keeps the step count."""
    (p, _) = _params(2)
    opt = VisibleAdam([{"params": [p], "lr": 0.1, "name": "means"}])
    p.grad = torch.ones_like(p)
    opt.step(torch.tensor([3, 7]))
    keep = torch.tensor([7, 3, 0])
    new = p.detach()[keep].clone().requires_grad_(True)
    swap_param(opt, opt.param_groups[0], new, lambda _, m: m[keep])
    st = opt.state[new]
    assert float(st["step"]) == 1.0 and st["exp_avg"].shape == (3, 3)
    torch.testing.assert_close(st["exp_avg"][:, 0], torch.tensor([0.1, 0.1, 0.0], dtype=torch.float64))
    new.grad = torch.ones_like(new)
    opt.step(torch.tensor([2]))  # the surgery's rows are the optimiser's rows
    assert float(opt.state[new]["step"]) == 2.0 and opt.state[new]["exp_avg"][2, 0] > 0
