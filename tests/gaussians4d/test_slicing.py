"""Slicing of 4D Gaussians against float64 references (stage 06, issue 9)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dshgs.raster.sh import eval_sh
from dshgs.gaussians4d import sh4d, slicing
from dshgs.gaussians4d.demote import rotmat_to_quat
from dshgs.raster.projection import quat_to_rotmat

torch.set_num_threads(2)


def _hamilton(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Quaternion product p q (wxyz), float64, written out independently of the code."""
    a1, b1, c1, d1 = p
    a2, b2, c2, d2 = q
    return np.array([a1 * a2 - b1 * b2 - c1 * c2 - d1 * d2,
                     a1 * b2 + b1 * a2 + c1 * d2 - d1 * c2,
                     a1 * c2 - b1 * d2 + c1 * a2 + d1 * b2,
                     a1 * d2 + b1 * c2 - c1 * b2 + d1 * a2])


def _conj(q):
    return q * np.array([1.0, -1, -1, -1])


def _reference_rotation(ql: np.ndarray, qr: np.ndarray) -> np.ndarray:
    """R [4,4] with R v = q_l v conj(q_r) for unit q_l, q_r (columns = images of e_i)."""
    ql, qr = ql / np.linalg.norm(ql), qr / np.linalg.norm(qr)
    return np.stack([_hamilton(_hamilton(ql, e), _conj(qr)) for e in np.eye(4)], 1)


def _random(n, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 4, generator=g, dtype=dtype)
    log_scales = torch.randn(n, 4, generator=g, dtype=dtype) * 0.7 - 1.0
    ql = torch.randn(n, 4, generator=g, dtype=dtype) * 2
    qr = torch.randn(n, 4, generator=g, dtype=dtype) * 0.5
    return means, log_scales, ql, qr


def _reference_slice(mean4, log_scales, ql, qr, t):
    """Float64 numpy: Sigma = R S S^T R^T; conditional mean/cov by the textbook formulas."""
    R = _reference_rotation(ql, qr)
    S = np.diag(np.exp(log_scales))
    cov = R @ S @ S.T @ R.T
    sxx, sxt, stt = cov[:3, :3], cov[:3, 3], cov[3, 3]
    mean = mean4[:3] + sxt / stt * (t - mean4[3])
    ccov = sxx - np.outer(sxt, sxt) / stt
    p = np.exp(-0.5 * (t - mean4[3]) ** 2 / stt)
    return cov, mean, ccov, p


def test_rotation_4d_orthonormal_det_plus_one_and_matches_quaternion_products():
    g = torch.Generator().manual_seed(1)
    ql = torch.randn(500, 4, generator=g, dtype=torch.float64) * 3
    qr = torch.randn(500, 4, generator=g, dtype=torch.float64) * 0.1
    R = slicing.rotation_4d(ql, qr)
    eye = torch.eye(4, dtype=torch.float64).expand(500, 4, 4)
    assert torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(500, dtype=torch.float64), atol=1e-12)
    for i in range(0, 500, 50):
        ref = _reference_rotation(ql[i].numpy(), qr[i].numpy())
        np.testing.assert_allclose(R[i].numpy(), ref, atol=1e-12)
    # float32 too: orthonormal to float precision
    R32 = slicing.rotation_4d(ql.float(), qr.float())
    assert torch.allclose(R32 @ R32.transpose(1, 2), eye.float(), atol=2e-6)
    assert torch.allclose(torch.linalg.det(R32), torch.ones(500), atol=2e-6)


def test_time_variance_is_the_textbook_sigma_tt_in_float64_and_float32():
    """time_variance writes out R's time row alone (the per-step cull of every 4D Gaussian);
    it must be Sigma_tt of R S S^T R^T, on the independent quaternion-product reference."""
    _, ls, ql, qr = _random(200, seed=7)
    ref = np.array([_reference_slice(np.zeros(4), ls[i].numpy(), ql[i].numpy(), qr[i].numpy(),
                                     0.0)[0][3, 3] for i in range(200)])
    np.testing.assert_allclose(slicing.time_variance(ls, ql, qr).numpy(), ref, rtol=1e-12)
    np.testing.assert_allclose(slicing.time_variance(ls.float(), ql.float(), qr.float()).double().numpy(),
                               ref, rtol=2e-5)
    np.testing.assert_allclose(slicing.time_row(ql, qr).numpy(), slicing.rotation_4d(ql, qr)[:, 3].numpy(),
                               atol=1e-14)


def test_covariance_and_slice_match_float64_reference():
    means, ls, ql, qr = _random(64, seed=2)
    times = [0.0, 0.37, -1.2, 2.5]
    cov = slicing.covariance_4d(ls.float(), ql.float(), qr.float())
    for i in range(64):
        ref_cov = _reference_slice(means[i].numpy(), ls[i].numpy(), ql[i].numpy(), qr[i].numpy(), 0.0)[0]
        np.testing.assert_allclose(cov[i].double().numpy(), ref_cov, rtol=1e-5, atol=1e-6)
    for t in times:
        # float32 computation against the float64 textbook formulas
        m, c, p = slicing.slice_at(means.float(), ls.float(), ql.float(), qr.float(), t)
        for i in range(64):
            _, rm, rc, rp = _reference_slice(means[i].numpy(), ls[i].numpy(), ql[i].numpy(),
                                             qr[i].numpy(), t)
            scale = np.abs(rc).max()
            np.testing.assert_allclose(m[i].double().numpy(), rm, rtol=1e-4, atol=1e-5 * (1 + np.abs(rm).max()))
            np.testing.assert_allclose(c[i].double().numpy(), rc, atol=2e-5 * scale)
            np.testing.assert_allclose(float(p[i]), rp, rtol=1e-4, atol=1e-7)
        # and the marginal helper agrees with slice_at
        var = slicing.time_variance(ls.float(), ql.float(), qr.float())
        assert torch.allclose(slicing.marginal(t, means[:, 3].float(), var), p, rtol=1e-5, atol=1e-8)


def test_conditional_covariance_is_inverse_of_precision_block():
    """Independent identity: Sigma|t = inv((Sigma^-1)_xyz), and it is PSD."""
    means, ls, ql, qr = _random(32, seed=3)
    _, c, _ = slicing.slice_at(means, ls, ql, qr, 0.3)
    full = slicing.covariance_4d(ls, ql, qr)
    prec = torch.linalg.inv(full)[:, :3, :3]
    assert torch.allclose(c, torch.linalg.inv(prec), rtol=1e-8, atol=1e-12)
    assert (torch.linalg.eigvalsh(c) > 0).all()


def test_zero_space_time_correlation_slices_to_a_fixed_3d_gaussian():
    """With R fixing the t axis (q_r = conj(k) q_l k), Sigma_xyz,t = 0: the slice has the
    same mean and covariance at every t, equal to the 3D Gaussian R3 S3^2 R3^T."""
    g = torch.Generator().manual_seed(4)
    n = 16
    ql = torch.randn(n, 4, generator=g, dtype=torch.float64)
    k = np.array([0.0, 0, 0, 1])
    qr = torch.tensor(np.stack([_hamilton(_hamilton(_conj(k), q), k) for q in ql.numpy()]))
    ls = torch.randn(n, 4, generator=g, dtype=torch.float64) * 0.5 - 1
    means = torch.randn(n, 4, generator=g, dtype=torch.float64)
    full = slicing.covariance_4d(ls, ql, qr)
    assert full[:, :3, 3].abs().max() < 1e-12
    R = slicing.rotation_4d(ql, qr)
    R3 = R[:, :3, :3]
    ref_cov = R3 @ torch.diag_embed(torch.exp(2 * ls[:, :3])) @ R3.transpose(1, 2)
    for t in (-3.0, 0.0, 0.5, 10.0):
        m, c, p = slicing.slice_at(means, ls, ql, qr, t)
        assert torch.allclose(m, means[:, :3], atol=1e-12)
        assert torch.allclose(c, ref_cov, atol=1e-12)
        ref_p = torch.exp(-0.5 * (t - means[:, 3]) ** 2 / torch.exp(2 * ls[:, 3]))
        assert torch.allclose(p, ref_p, rtol=1e-10, atol=1e-300)
    # the simplest case: identity rotations
    ident = torch.zeros(n, 4, dtype=torch.float64)
    ident[:, 0] = 1
    m, c, _ = slicing.slice_at(means, ls, ident, ident, 0.77)
    assert torch.allclose(m, means[:, :3])
    assert torch.allclose(c, torch.diag_embed(torch.exp(2 * ls[:, :3])), atol=1e-14)


@pytest.mark.parametrize("case", ["tiny_time_std", "far_in_time", "nearly_zero_quaternions"])
def test_gradients_finite_on_hard_cases(case):
    g = torch.Generator().manual_seed(5)
    n = 64
    means = torch.randn(n, 4, generator=g)
    ls = torch.randn(n, 4, generator=g) * 0.3 - 2
    ql = torch.randn(n, 4, generator=g)
    qr = torch.randn(n, 4, generator=g)
    t = 0.5
    if case == "tiny_time_std":
        ls[:, 3] = np.log(1e-7)
        ls[:, :3] = np.log(1e-7)  # every axis tiny: Sigma_tt ~ 1e-14 whatever the rotation
        means[:, 3] = 0.5 + 1e-8 * torch.randn(n, generator=g)
    elif case == "far_in_time":
        ls[:, 3] = np.log(1e-3)
        means[:, 3] = 1e3
    else:
        ql = ql * 1e-20
        qr = qr * 1e-20
    params = [x.clone().requires_grad_(True) for x in (means, ls, ql, qr)]
    m, c, p = slicing.slice_at(*params, t)
    assert torch.isfinite(m).all() and torch.isfinite(c).all() and torch.isfinite(p).all()
    assert (p >= 0).all() and (p <= 1).all()
    loss = m.sum() + c.sum() + p.sum() + (m * p[:, None]).sum()
    loss.backward()
    for x in params:
        assert torch.isfinite(x.grad).all(), case
    if case == "far_in_time":
        assert p.max() == 0.0  # fully culled, and it must not break anything


def test_slice_gradients_match_finite_differences():
    means, ls, ql, qr = _random(4, seed=6)
    inputs = tuple(x.clone().requires_grad_(True) for x in (means, ls, ql, qr))

    def f(*a):
        m, c, p = slicing.slice_at(*a, 0.4)
        return m, c, p
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6)


def test_time_basis_sh_matches_4dgs_formula():
    g = torch.Generator().manual_seed(7)
    n, deg, T = 10, 2, 2
    K = (deg + 1) ** 2
    sh = torch.randn(n, K * (T + 1), 3, generator=g, dtype=torch.float64)
    mu_t = torch.rand(n, generator=g, dtype=torch.float64)
    dirs = torch.randn(n, 3, generator=g, dtype=torch.float64)
    t = 0.8
    period = 1.0
    got = eval_sh(deg, sh4d.coefficients_at(sh, mu_t, t, deg, T, period), dirs)
    ref = sum(np.cos(2 * np.pi * k * (t - mu_t.numpy()) / period)[:, None]
              * eval_sh(deg, sh[:, k * K:(k + 1) * K], dirs).numpy() for k in range(T + 1))
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-12, atol=1e-12)
    # plain SH: time has no effect
    plain = torch.randn(n, K, 3, dtype=torch.float64)
    assert torch.equal(sh4d.coefficients_at(plain, mu_t, 0.1, deg, 0), plain)
    assert sh4d.num_coefficients(3, 1) == 32  # 4DGS's layout for degree 3 and one time band


def test_rotmat_to_quat_roundtrip():
    g = torch.Generator().manual_seed(8)
    q = torch.randn(300, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[:, :1] < 0, -q, q)
    R = quat_to_rotmat(q)
    back = rotmat_to_quat(R)
    assert torch.allclose(back, q, atol=1e-10)


def test_left_right_quaternions_recovered_from_a_4d_rotation():
    g = torch.Generator().manual_seed(9)
    a = torch.randn(200, 4, generator=g, dtype=torch.float64)
    b = torch.randn(200, 4, generator=g, dtype=torch.float64)
    R = slicing.rotation_4d(a, b)
    ql, qr = slicing.quaternions_from_rotation_4d(R)
    assert torch.allclose(slicing.rotation_4d(ql, qr), R, atol=1e-12)
    an = a / a.norm(dim=-1, keepdim=True)
    sign = torch.sign((ql * an).sum(-1, keepdim=True))  # (q_l, q_r) ~ (-q_l, -q_r)
    assert torch.allclose(ql, sign * an, atol=1e-10)


def test_moving_gaussian_slices_to_a_fixed_size_gaussian_moving_with_the_velocity():
    g = torch.Generator().manual_seed(10)
    n = 40
    s = torch.rand(n, generator=g, dtype=torch.float64) * 0.1 + 0.01
    st = torch.rand(n, generator=g, dtype=torch.float64) * 0.3 + 0.02
    v = torch.randn(n, 3, generator=g, dtype=torch.float64) * 2
    ls, ql, qr = slicing.moving_gaussian(s, st, v)
    mu = torch.randn(n, 4, generator=g, dtype=torch.float64)
    for t in (-0.5, 0.1, 0.9):
        m, c, p = slicing.slice_at(mu, ls.double(), ql.double(), qr.double(), t)
        ref_m = mu[:, :3] + v * (t - mu[:, 3:4])
        assert torch.allclose(m, ref_m, rtol=1e-5, atol=1e-5)
        assert torch.allclose(c, torch.diag_embed(s[:, None].expand(n, 3) ** 2), rtol=1e-4, atol=1e-9)
        assert torch.allclose(p, torch.exp(-0.5 * (t - mu[:, 3]) ** 2 / st ** 2), rtol=1e-4)
