"""4D Gaussians sliced at a time t (Yang et al., ICLR 2024, "4DGS"; paper §3.2).

A 4D Gaussian over (x, y, z, t) has mean mu [4] and covariance Sigma = R S S^T R^T, with
S = diag(exp(log_scales)) [4] and R a 4D rotation built from a left and a right unit
quaternion, R = M_l(q_l) M_r(q_r) (every rotation of R^4 is such a product, once up to
the sign of both). Blocks: Sigma_xyz [3,3], Sigma_xyz,t [3], Sigma_tt scalar.

At time t it renders as the conditional 3D Gaussian

    mu|t    = mu_xyz + Sigma_xyz,t / Sigma_tt * (t - mu_t)
    Sigma|t = Sigma_xyz - Sigma_xyz,t Sigma_xyz,t^T / Sigma_tt

with its opacity multiplied by the (unnormalised) marginal

    p(t) = exp(-(t - mu_t)^2 / (2 Sigma_tt)).

Numerics: with L = R S (rows L_x [3,4] and l_t [4]), Sigma_xyz = L_x L_x^T,
Sigma_xyz,t = L_x l_t, Sigma_tt = |l_t|^2, so with u = l_t / |l_t| the conditional
covariance is L_x (I - u u^T) L_x^T = M M^T, M = L_x - (L_x u) u^T. Computing it that way
keeps it symmetric positive semi-definite in float32 even when Sigma_tt is tiny (the
Schur complement written out loses that to cancellation), and the velocity
Sigma_xyz,t / Sigma_tt = (L_x u) / |l_t| needs one division by a clamped norm only.

Times are normalised: frame i of F maps to t = i / (F - 1) in [0, 1] (see `frame_times`).
"""
from __future__ import annotations

import torch
from torch import Tensor

from . import slice_cpp

# Gaussians whose marginal p(t) falls below this at time t are not rendered at t (4DGS).
CULL_THRESHOLD = 0.05
# |l_t| (the temporal standard deviation) is clamped to this before dividing by it.
MIN_TIME_STD = 1e-6


def normalize_quat(q: Tensor) -> Tensor:
    """Unit quaternions [...,4]; norms below 1e-12 are treated as 1e-12 (finite gradients)."""
    return q * torch.rsqrt((q * q).sum(-1, keepdim=True).clamp_min(1e-24))


def left_matrix(q: Tensor) -> Tensor:
    """M_l(q) [...,4,4]: left multiplication v -> q v by the unit quaternion q = (a,b,c,d),
    with 4-vectors read as quaternions (w=x, ...) in the order of (x, y, z, t)."""
    a, b, c, d = q.unbind(-1)
    rows = [a, -b, -c, -d,
            b, a, -d, c,
            c, d, a, -b,
            d, -c, b, a]
    return torch.stack(rows, -1).reshape(q.shape[:-1] + (4, 4))


def right_matrix(q: Tensor) -> Tensor:
    """M_r(q) [...,4,4]: right multiplication by the conjugate, v -> v conj(q), the
    convention of 4DGS's `build_rotation_4d`, so parameters mean the same there."""
    p, q1, r, s = q.unbind(-1)
    rows = [p, q1, r, s,
            -q1, p, -s, r,
            -r, s, p, -q1,
            -s, -r, q1, p]
    return torch.stack(rows, -1).reshape(q.shape[:-1] + (4, 4))


def rotation_4d(q_left: Tensor, q_right: Tensor) -> Tensor:
    """R = M_l(q_l) M_r(q_r) [N,4,4] from quaternions [N,4] (any norm; normalised here)."""
    Ml = left_matrix(normalize_quat(q_left))
    Mr = right_matrix(normalize_quat(q_right))
    # broadcast product instead of a batched matmul (faster for small matrices on CPU)
    return (Ml[..., :, :, None] * Mr[..., None, :, :]).sum(-2)


def scale_rotation_4d(log_scales: Tensor, q_left: Tensor, q_right: Tensor) -> Tensor:
    """L = R S [N,4,4], S = diag(exp(log_scales)); Sigma = L L^T."""
    return rotation_4d(q_left, q_right) * torch.exp(log_scales)[..., None, :]


def covariance_4d(log_scales: Tensor, q_left: Tensor, q_right: Tensor) -> Tensor:
    """Sigma = R S S^T R^T [N,4,4]."""
    L = scale_rotation_4d(log_scales, q_left, q_right)
    return (L[..., :, None, :] * L[..., None, :, :]).sum(-1)


def time_row(q_left: Tensor, q_right: Tensor) -> Tensor:
    """R[3, :] [N,4], the time row of rotation_4d(q_left, q_right), written out: row 3 of
    M_l(q_l) = (d, -c, b, a) times M_r(q_r). 16 products per Gaussian instead of the 64 of
    the full R, and no [N,4,4] temporaries: every training step culls every 4D Gaussian by
    its marginal, so on a long clip this row is most of that step's cost outside the
    rasterizer."""
    a, b, c, d = normalize_quat(q_left).unbind(-1)
    p, q, r, s = normalize_quat(q_right).unbind(-1)
    return torch.stack([d * p + c * q - b * r - a * s,
                        d * q - c * p + b * s - a * r,
                        d * r + c * s + b * p + a * q,
                        d * s - c * r - b * q + a * p], -1)


def time_variance(log_scales: Tensor, q_left: Tensor, q_right: Tensor) -> Tensor:
    """Sigma_tt = |l_t|^2 [N], l_t = R[3, :] S."""
    lt = time_row(q_left, q_right) * torch.exp(log_scales)
    return (lt * lt).sum(-1)


def marginal(t: float | Tensor, mu_t: Tensor, sigma_tt: Tensor) -> Tensor:
    """p(t) = exp(-(t - mu_t)^2 / (2 Sigma_tt)) [N] (1 at the Gaussian's own time)."""
    d = t - mu_t
    return torch.exp(-0.5 * d * d / sigma_tt.clamp_min(MIN_TIME_STD ** 2))


def slice_at(means4d: Tensor, log_scales: Tensor, q_left: Tensor, q_right: Tensor,
             t: float | Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The 3D Gaussians at time t.

    means4d [N,4] (x, y, z, t), log_scales [N,4], q_left [N,4], q_right [N,4] (wxyz, any
    norm), t a float or a 0-d tensor (normalised time).
    Returns mean [N,3], covariance [N,3,3] (symmetric PSD) and marginal p(t) [N].
    On the CPU this is the compiled op (slice_cpp: the same maths in one loop over
    Gaussians with a hand-written backward; ~17x faster forward + backward at M = 5k,
    bench/results/slice4d.json); elsewhere, or with slice_cpp.ENABLED off,
    `slice_at_torch`, the reference.
    """
    xyz, mu_t = means4d[..., :3], means4d[..., 3]
    if slice_cpp.usable(xyz, mu_t, log_scales, q_left, q_right, t):
        return slice_cpp.slice_rows(xyz, mu_t, log_scales, q_left, q_right, None, float(t),
                                    MIN_TIME_STD)
    return slice_at_torch(means4d, log_scales, q_left, q_right, t)


def slice_at_torch(means4d: Tensor, log_scales: Tensor, q_left: Tensor, q_right: Tensor,
                   t: float | Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """slice_at in PyTorch ops (any device, batched shapes, t differentiable): the
    reference the compiled op is tested against."""
    L = scale_rotation_4d(log_scales, q_left, q_right)
    Lx, lt = L[..., :3, :], L[..., 3, :]  # [N,3,4], [N,4]
    std_t = torch.sqrt((lt * lt).sum(-1).clamp_min(MIN_TIME_STD ** 2))  # [N]
    u = lt / std_t[..., None]
    Lx_u = (Lx * u[..., None, :]).sum(-1)  # [N,3] = Sigma_xyz,t / |l_t|
    dt = t - means4d[..., 3]
    mean = means4d[..., :3] + Lx_u * (dt / std_t)[..., None]
    M = Lx - Lx_u[..., :, None] * u[..., None, :]
    cov = (M[..., :, None, :] * M[..., None, :, :]).sum(-1)
    p = torch.exp(-0.5 * (dt / std_t) ** 2)
    return mean, cov, p


def velocity(log_scales: Tensor, q_left: Tensor, q_right: Tensor) -> Tensor:
    """d(mu|t)/dt = Sigma_xyz,t / Sigma_tt [N,3] (world units per unit of normalised time)."""
    L = scale_rotation_4d(log_scales, q_left, q_right)
    Lx, lt = L[..., :3, :], L[..., 3, :]
    var_t = (lt * lt).sum(-1).clamp_min(MIN_TIME_STD ** 2)
    return (Lx * lt[..., None, :]).sum(-1) / var_t[..., None]


def frame_times(n_frames: int) -> Tensor:
    """Normalised time of each frame [F] float32: i / (F - 1), or 0 for a single frame."""
    if n_frames <= 1:
        return torch.zeros(max(n_frames, 0))
    return torch.arange(n_frames, dtype=torch.float32) / (n_frames - 1)


def quaternions_from_rotation_4d(R: Tensor) -> tuple[Tensor, Tensor]:
    """(q_l, q_r) [N,4] unit quaternions with rotation_4d(q_l, q_r) = R [N,4,4] (R in SO(4)).

    The 16 products M_l(e_k) M_r(e_l) of the unit-quaternion basis are an orthogonal basis
    of 4x4 matrices (each of squared Frobenius norm 4), and R = M_l(a) M_r(b) has the
    coordinates C_kl = a_k b_l there; a is C's largest column normalised, b = C^T a.
    (q_l, q_r) and (-q_l, -q_r) give the same R; q_l is returned with a_k >= 0 on the
    component of largest magnitude.
    """
    eye = torch.eye(4, dtype=R.dtype, device=R.device)
    basis = (left_matrix(eye)[:, None, :, :, None] * right_matrix(eye)[None, :, None, :, :]).sum(-2)
    C = (basis[None] * R[:, None, None]).sum((-1, -2)) / 4.0  # [N,4,4]
    col = C.norm(dim=1).argmax(-1)  # the column of C with the largest norm
    a = C[torch.arange(R.shape[0]), :, col]
    a = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    b = (C * a[..., None]).sum(1)
    b = b / b.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return a, b


def moving_gaussian(spatial_std: Tensor, time_std: Tensor, vel: Tensor
                    ) -> tuple[Tensor, Tensor, Tensor]:
    """(log_scales [N,4], q_l, q_r) of 4D Gaussians that slice to an isotropic 3D Gaussian
    of std spatial_std [N] moving with velocity vel [N,3] (units per unit of normalised
    time), with marginal std time_std [N]:
        Sigma = [[s^2 I + st^2 v v^T, st^2 v], [st^2 v^T, st^2]],
    so Sigma_xyz,t / Sigma_tt = v, Sigma|t = s^2 I and Sigma_tt = st^2. Built in float64
    (the eigendecomposition of a sheared covariance), returned in spatial_std's dtype."""
    s2, st2 = spatial_std.double() ** 2, time_std.double() ** 2
    v = vel.double()
    n = v.shape[0]
    cov = torch.zeros(n, 4, 4, dtype=torch.float64, device=v.device)
    cov[:, :3, :3] = s2[:, None, None] * torch.eye(3, dtype=torch.float64, device=v.device) \
        + st2[:, None, None] * v[:, :, None] * v[:, None, :]
    cov[:, :3, 3] = cov[:, 3, :3] = st2[:, None] * v
    cov[:, 3, 3] = st2
    evals, Q = torch.linalg.eigh(cov)
    Q[:, :, 0] *= torch.sign(torch.linalg.det(Q))[:, None]  # a proper rotation
    ql, qr = quaternions_from_rotation_4d(Q)
    log_scales = 0.5 * evals.clamp_min(1e-30).log()
    dt = spatial_std.dtype
    return log_scales.to(dt), ql.to(dt), qr.to(dt)
