"""The compiled 4D slice (gaussians4d/slice_cpp.py, raster/kernel/slice4d.h) against the
PyTorch reference slicing.slice_at_torch, forward and backward, on random and hard inputs."""
from __future__ import annotations

import os

import pytest
import torch

from dshgs.gaussians4d import slice_cpp, slicing
from dshgs.gaussians4d.model import PARAM_NAMES, Gaussians4D
from dshgs.raster import cpu_ext

torch.set_num_threads(2)

_EXT = None if os.environ.get("DSHGS_RASTER", "").lower() == "torch" else cpu_ext.load()
pytestmark = pytest.mark.skipif(
    _EXT is None, reason="DSHGS_RASTER=torch turns the compiled op off" if
    os.environ.get("DSHGS_RASTER", "").lower() == "torch" else
    f"the CPU kernel does not compile here ({cpu_ext.failure_reason()})")


def _inputs(n: int, seed: int) -> tuple[torch.Tensor, ...]:
    """float32 means4d, log_scales, q_left, q_right [n,4]: random rows, then hard ones."""
    g = torch.Generator().manual_seed(seed)
    m4 = torch.randn(n, 4, generator=g)
    m4[:, 3] = torch.rand(n, generator=g)
    ls = torch.randn(n, 4, generator=g) * 0.7 - 1.5
    ql = torch.randn(n, 4, generator=g) * 2
    qr = torch.randn(n, 4, generator=g) * 0.5
    k = n // 8
    ql[0:k] *= 1e-14            # norm ~1e-14: below normalize_quat's 1e-12 floor
    qr[k:2 * k] *= 1e-11        # norm ~1e-11: just above it
    # tiny scales (s ~ 1e-8; anisotropic: an isotropic Gaussian's covariance does not depend
    # on its rotation, so its quaternion gradients would be rounding noise in both codes)
    ls[2 * k:3 * k] = -18.0 + torch.randn(k, 4, generator=g)
    ls[3 * k:4 * k, :3] = 6.0   # huge spatial scales (s ~ 400)
    m4[4 * k:5 * k, 3] = torch.where(torch.arange(k) % 2 == 0, 4.0, -3.0)  # dt far from mu_t
    # time std at the floor: identity rotation, log time scale -30 (|l_t| ~ 1e-13 < 1e-6)
    ql[5 * k:6 * k] = torch.tensor([1.0, 0, 0, 0])
    qr[5 * k:6 * k] = torch.tensor([1.0, 0, 0, 0])
    ls[5 * k:6 * k, 3] = -30.0
    ls[5 * k:6 * k:2, 1] = -30.0  # some of them degenerate in space too
    return m4, ls, ql, qr


def _upstream(n: int, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed + 100)
    return torch.randn(n, 3, generator=g), torch.randn(n, 3, 3, generator=g), torch.randn(n, generator=g)


def _close(got: torch.Tensor, want: torch.Tensor, rel: float, floor: float = 1e-30) -> float:
    """Worst |got - want| / (rel * (|want| + row_scale)), with row_scale a 1e-3 share of
    the row's largest |want| (an entry that cancels to ~0 is judged against its row);
    <= 1 passes. Returned so a failure prints it."""
    got, want = got.double().reshape(got.shape[0], -1), want.double().reshape(want.shape[0], -1)
    row = want.abs().amax(1, keepdim=True) * 1e-3 + floor
    return float(((got - want).abs() / (rel * (want.abs() + row))).max())


def _reference(m4, ls, ql, qr, t, ups):
    """slice_at_torch in float64 on the same values, and autograd's input gradients."""
    ins = [x.double().requires_grad_(True) for x in (m4, ls, ql, qr)]
    out = slicing.slice_at_torch(*ins, t)
    loss = sum((o * u.double()).sum() for o, u in zip(out, ups))
    grads = torch.autograd.grad(loss, ins)
    return [o.detach() for o in out], grads


def _fused(m4, ls, ql, qr, t, ups):
    ins = [x.clone().requires_grad_(True) for x in (m4, ls, ql, qr)]
    assert slice_cpp.usable(ins[0][:, :3], ins[0][:, 3], *ins[1:], t)
    out = slicing.slice_at(*ins, t)
    loss = sum((o * u.to(o.dtype)).sum() for o, u in zip(out, ups))
    grads = torch.autograd.grad(loss, ins)
    return [o.detach() for o in out], grads


@pytest.mark.parametrize("t", [0.0, 0.37, 1.0])
def test_fused_slice_matches_float64_reference_float32_inputs(t):
    n = 800
    m4, ls, ql, qr = _inputs(n, seed=3)
    ups = _upstream(n, 3)
    (rm, rc, rp), rg = _reference(m4, ls, ql, qr, t, ups)
    (fm, fc, fp), fg = _fused(m4, ls, ql, qr, t, ups)
    assert fm.dtype == fc.dtype == fp.dtype == torch.float32
    assert fc.shape == (n, 3, 3) and fm.shape == (n, 3) and fp.shape == (n,)
    assert _close(fm, rm, 1e-5) <= 1
    assert _close(fc, rc, 1e-5) <= 1
    assert _close(fp[:, None], rp[:, None], 1e-5) <= 1
    # the hard rows really are hard: floored time std gives p = 0 off its own time, and
    # the floored quaternions rotate nothing (their L is 1e-14-scale)
    k = n // 8
    assert float(rp[5 * k:6 * k].max()) < 1e-30 or t in (0.0, 1.0)
    for name, a, b in zip(("means4d", "log_scales", "q_left", "q_right"), fg, rg):
        assert torch.isfinite(a).all(), name
        assert _close(a, b, 1e-4) <= 1, name
    # gradients of clamped quaternions pass at 1 / floor: large but exact
    assert float(fg[2][:k].abs().max()) > 1e6


def test_fused_slice_float64_inputs_agree_to_float64_rounding():
    n = 400
    m4, ls, ql, qr = (x.double() for x in _inputs(n, seed=5))
    ups = _upstream(n, 5)
    (rm, rc, rp), rg = _reference(m4, ls, ql, qr, 0.61, ups)
    (fm, fc, fp), fg = _fused(m4, ls, ql, qr, 0.61, ups)
    assert fm.dtype == torch.float64
    for a, b in ((fm, rm), (fc, rc), (fp[:, None], rp[:, None])):
        assert _close(a, b, 1e-9) <= 1
    for a, b in zip(fg, rg):
        assert _close(a, b, 1e-8) <= 1


def test_fused_slice_of_indexed_rows_equals_gathering_first():
    m4, ls, ql, qr = _inputs(300, seed=7)
    index = torch.tensor([4, 17, 18, 150, 299, 0])
    ups = _upstream(6, 7)
    xyz, tm = (m4[:, :3].clone().requires_grad_(True), m4[:, 3].clone().requires_grad_(True))
    p = [x.clone().requires_grad_(True) for x in (ls, ql, qr)]
    out = slice_cpp.slice_rows(xyz, tm, *p, index, 0.4, slicing.MIN_TIME_STD)
    sum((o * u).sum() for o, u in zip(out, ups)).backward()
    (rm, rc, rp), rg = _reference(m4[index], ls[index], ql[index], qr[index], 0.4, ups)
    assert _close(out[0], rm, 1e-5) <= 1 and _close(out[1], rc, 1e-5) <= 1
    assert _close(out[2][:, None], rp[:, None], 1e-5) <= 1
    # full-size gradients, exactly zero outside the indexed rows
    rest = torch.ones(300, dtype=torch.bool)
    rest[index] = False
    for leaf in (xyz, tm, *p):
        assert leaf.grad.shape[0] == 300 and float(leaf.grad[rest].abs().max()) == 0.0
    assert _close(xyz.grad[index], rg[0][:, :3], 1e-4) <= 1
    assert _close(tm.grad[index][:, None], rg[0][:, 3:], 1e-4) <= 1
    for leaf, want in zip(p, rg[1:]):
        assert _close(leaf.grad[index], want, 1e-4) <= 1
    with pytest.raises(RuntimeError, match="out of range"):
        slice_cpp.slice_rows(xyz, tm, *p, torch.tensor([300]), 0.4, slicing.MIN_TIME_STD)


def test_fused_cull_keeps_the_reference_rows():
    m4, ls, ql, qr = _inputs(5000, seed=9)
    ls[:, 3] = torch.linspace(-5, 1, 5000)  # time stds from 0.007 to 2.7: every verdict
    t = 0.3
    var = slicing.time_variance(ls, ql, qr)
    p_ref = slicing.marginal(t, m4[:, 3], var)
    want = torch.nonzero(p_ref >= slicing.CULL_THRESHOLD).flatten()
    got = slice_cpp.cull_index(m4[:, 3], ls, ql, qr, t, slicing.MIN_TIME_STD, slicing.CULL_THRESHOLD)
    assert got.dtype == torch.int64 and 500 < got.numel() < 4500
    # any disagreement is a Gaussian within float32 rounding of the threshold
    diff = set(got.tolist()) ^ set(want.tolist())
    assert all(abs(float(p_ref[i]) / slicing.CULL_THRESHOLD - 1) < 1e-5 for i in diff)
    assert len(diff) <= 2


def _model(n: int, seed: int) -> Gaussians4D:
    g = torch.Generator().manual_seed(seed)
    m = Gaussians4D.from_points(torch.randn(n, 3, generator=g) + torch.tensor([0, 0, 3.0]),
                                torch.rand(n, generator=g), torch.rand(n, 3, generator=g), 0.05,
                                0.1, sh_degree=1, time_degree=1,
                                velocity=torch.randn(n, 3, generator=g) * 0.5)
    # tilt them off the constructor's exact rotations so every term of the slice is live
    m.params["q_left"] += 0.05 * torch.randn(n, 4, generator=g)
    m.params["q_right"] += 0.05 * torch.randn(n, 4, generator=g)
    m.params["log_scales"] += 0.2 * torch.randn(n, 4, generator=g)
    return m.requires_grad_(True)


def test_at_time_fused_equals_reference(monkeypatch):
    t = 0.45
    m = _model(3000, seed=11)
    # the reference on the same values in float64, so the comparison measures the fused
    # op's error, not float32 PyTorch's (which cancels digits in M = L_x - w u^T)
    ref = _model(3000, seed=11)
    ref.params = {k: v.detach().double().requires_grad_(True) for k, v in ref.params.items()}
    out = m.at_time(t)
    monkeypatch.setattr(slice_cpp, "ENABLED", False)
    want = ref.at_time(t)
    assert torch.equal(out["index"], want["index"]) and 100 < out["index"].numel() < 2900
    for k in ("means", "covars", "opacities", "sh", "marginal"):
        assert _close(out[k], want[k].double(), 1e-5, floor=1e-12) <= 1, k
    g = torch.Generator().manual_seed(1)
    for model, o in ((m, out), (ref, want)):
        sum((o[k] * torch.randn(o[k].shape, generator=g).to(o[k].dtype)).sum()
            for k in ("means", "covars", "opacities", "sh")).backward()
        g.manual_seed(1)
    for k in PARAM_NAMES:
        a, b = m.params[k].grad, ref.params[k].grad
        assert a.shape == b.shape, k
        # sh's gradient never passes through the fused op: there the float64 reference
        # differs from any float32 evaluation of the time basis by ~1e-4
        assert _close(a, b, 1e-3 if k == "sh" else 1e-4, floor=1e-12) <= 1, k


def test_fallbacks(monkeypatch):
    m4, ls, ql, qr = _inputs(10, seed=1)
    args = (m4[:, :3], m4[:, 3], ls, ql, qr)
    assert slice_cpp.usable(*args, t=0.5)
    assert not slice_cpp.usable(*args, t=torch.tensor(0.5, requires_grad=True))
    assert not slice_cpp.usable(m4[None, :, :3], m4[None, :, 3], ls[None], ql[None], qr[None])
    assert not slice_cpp.usable(*(a.half() for a in args))
    monkeypatch.setenv("DSHGS_RASTER", "torch")
    assert not slice_cpp.usable(*args, t=0.5)
    monkeypatch.setenv("DSHGS_RASTER", "auto")
    monkeypatch.setattr(slice_cpp, "ENABLED", False)
    assert not slice_cpp.usable(*args, t=0.5)


def test_empty_model_and_empty_index():
    m = _model(50, seed=2)
    out = m.at_time(50.0)  # far past every Gaussian's time: nothing passes the cull
    assert out["index"].numel() == 0 and out["means"].shape == (0, 3) and out["covars"].shape == (0, 3, 3)
    e = Gaussians4D.empty()
    assert e.at_time(0.5)["index"].numel() == 0
