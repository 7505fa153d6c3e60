"""Camera pose refinement through the rasterizer (gsplat's `pose_opt`, nerfstudio's camera optimiser).

04's poses are only as good as its model: a rotation-only clip chains homographies, a
translating one is bundle-adjusted on features a pixel or so apart, and 05 then sees every
pixel of error as a blur it cannot learn. Each camera gets a 6-vector delta xi = (v, w),
zero at the start, acting in the camera frame:

    world_to_camera' = [exp(w) | v] @ world_to_camera

(w: axis-angle in radians, v: a translation in the normalised scene units of training).
The deltas of the training cameras learn with the Gaussians, from the same photometric
loss, with their mean rigid motion of the world held at zero (`remove_mean_motion`: the
gauge); a camera that is never trained on (held out, interpolated by 04) is fitted to the
frozen model afterwards (`fit_pose`), so every render and every later stage sees a camera
that agrees with the model. The deltas are small corrections (a fraction of a degree, a
fraction of a percent of the scene): the learning rate bounds how far they can go.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor


def axis_angle_to_matrix(w: Tensor) -> Tensor:
    """Rodrigues: axis-angle [..., 3] -> rotation [..., 3, 3], smooth through w = 0 (the
    series of sin(t)/t and (1 - cos t)/t^2 below 1e-4 rad keep the gradient finite)."""
    theta2 = (w * w).sum(-1, keepdim=True)[..., None]  # [..., 1, 1]
    small = theta2 < 1e-8
    theta = theta2.clamp_min(1e-16).sqrt()
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-16))
    zero = torch.zeros_like(w[..., 0])
    Kx = torch.stack([torch.stack([zero, -w[..., 2], w[..., 1]], -1),
                      torch.stack([w[..., 2], zero, -w[..., 0]], -1),
                      torch.stack([-w[..., 1], w[..., 0], zero], -1)], -2)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(Kx.shape)
    return eye + a * Kx + b * (Kx @ Kx)


def delta_matrix(xi: Tensor) -> Tensor:
    """xi [..., 6] = (v, w) -> [..., 4, 4] rigid transform [exp(w) | v]."""
    R = axis_angle_to_matrix(xi[..., 3:])
    top = torch.cat([R, xi[..., :3, None]], -1)
    bottom = torch.zeros(*xi.shape[:-1], 1, 4, dtype=xi.dtype, device=xi.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product of wxyz quaternions [..., 4] (broadcasting)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], -1)


def axis_angle_to_quat(w: Tensor) -> Tensor:
    """Axis-angle [3] -> unit wxyz quaternion [4], smooth through 0."""
    theta2 = (w * w).sum()
    theta = theta2.clamp_min(1e-16).sqrt()
    half = torch.where(theta2 < 1e-8, 0.5 - theta2 / 48, torch.sin(theta / 2) / theta)
    return torch.cat([torch.cos(theta / 2)[None], half * w])


def move_gaussians(means: Tensor, quats: Tensor, viewmat: Tensor, xi: Tensor) -> tuple[Tensor, Tensor]:
    """The Gaussians (means [N,3], wxyz quats [N,4]) moved by T = V^-1 [exp(w) | v] V, so that
    the unchanged camera V sees them exactly as the refined camera [exp(w) | v] V sees the
    originals (V T = D V). Why this way round: the compiled projection gives no camera
    gradient, but it does give the means' and quats' ones, and the chain through this rigid
    motion of N rows costs a few elementwise passes, not the PyTorch projection (+30 % a step
    at 100k Gaussians). At xi = 0 the means move by rounding only (R^T R is I to 1 ulp)."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    Rd = axis_angle_to_matrix(xi[3:])
    R_T = R.T @ Rd @ R
    t_T = R.T @ ((Rd - torch.eye(3, dtype=Rd.dtype, device=Rd.device)) @ t + xi[:3])
    q_T = axis_angle_to_quat(R.T @ xi[3:])  # the axis of R_T is R^T w, the angle the same
    return means @ R_T.T + t_T, quat_multiply(q_T, quats)


def render_refined(model, viewmat: Tensor, xi: Tensor, K: Tensor, width: int, height: int,
                   sh_degree: int, backgrounds: Tensor | None = None):
    """`model.render` from the refined camera [exp(w) | v] viewmat, differentiable in xi
    and in the Gaussians, on the compiled projection: the Gaussians are moved
    (`move_gaussians`) and their SH colours evaluated towards the refined camera's centre in
    the world frame (moving them would turn their view directions with them). viewmat [4,4],
    K [1,3,3]; returns what rasterize returns."""
    from ..raster import rasterize
    from ..raster.sh import eval_sh

    deg = min(sh_degree, model.max_sh_degree)
    means, quats = move_gaussians(model.means, model.params["quats"], viewmat, xi)
    with torch.no_grad():
        centre = torch.linalg.inv(delta_matrix(xi) @ viewmat)[:3, 3]
    colors = torch.clamp_min(eval_sh(deg, model.sh[None], (model.means - centre)[None]) + 0.5, 0.0)
    return rasterize(means, quats, model.scales, model.opacities, colors, viewmat[None], K, width, height,
                     backgrounds=backgrounds)


class PoseDeltas(torch.nn.Module):
    """One delta per camera, [C,6], zero-initialised (`xi`; training renders through
    `render_refined`, `refined` gives the cameras it learned)."""

    def __init__(self, n_cameras: int):
        super().__init__()
        self.xi = torch.nn.Parameter(torch.zeros(n_cameras, 6))

    @torch.no_grad()
    def remove_mean_motion(self, viewmats: Tensor, index: Tensor) -> None:
        """Fix the gauge without pinning any camera: the deltas of cameras `index` are made to
        average to no rigid motion of the world (to first order). Why: the Gaussians and all
        cameras can drift together unseen by the loss; pinning one camera to 04's pose instead
        leaves that camera's own error in place (DAVIS camel: the pinned first frame lost
        2.6 dB). BA's inner constraints, on the deltas.
        A camera-frame delta (v, w) of world_to_camera [R | t] is the world motion
        (R^T v + c x R^T w, R^T w), c = -R^T t its centre; the mean of those is taken back
        into each camera's frame, (R g_v + t x R g_w, R g_w), and subtracted."""
        if len(index) < 2:
            return
        R, t = viewmats[index, :3, :3], viewmats[index, :3, 3]
        xi = self.xi[index]
        Rt = R.transpose(1, 2)
        c = -(Rt @ t[..., None])[..., 0]
        w_world = (Rt @ xi[:, 3:, None])[..., 0]
        v_world = (Rt @ xi[:, :3, None])[..., 0] + torch.cross(c, w_world, dim=-1)
        g_v, g_w = v_world.mean(0), w_world.mean(0)
        Rg_w = R @ g_w
        back_v = R @ g_v + torch.cross(t, Rg_w, dim=-1)
        self.xi[index] = xi - torch.cat([back_v, Rg_w], -1)

    @torch.no_grad()
    def refined(self, viewmats: Tensor) -> Tensor:
        """Every camera's refined world_to_camera [C,4,4] (no gradient)."""
        return delta_matrix(self.xi) @ viewmats


class PoseOptimizer:
    """Adam on the deltas, stepping only the camera each step rendered.

    Why not torch's Adam: a camera has a gradient once per epoch (one of the training frames
    a step), but dense Adam moves every row every step on its stale momentum, so after each
    visit a camera coasts on for ~10 steps, ~6.5 x lr in all: at lr 1e-4 and a 1000 px focal
    length about 0.7 px, and the cameras ended training that far from the model they trained
    (DAVIS blackswan: refitting a trained camera to the final model afterwards gained 3-5 dB
    on its frame, 0.5-1.3 px of correction). Here only the rendered row moves (VisibleAdam:
    exact Adam on it), by about lr per visit, and lr decays exponentially to
    `final_fraction` x lr at the end (as the Gaussians' position rate does), so the cameras
    settle. Weight decay (gsplat's pose_opt_reg) acts on the stepped row's gradient."""

    def __init__(self, deltas: PoseDeltas, lr: float, weight_decay: float, final_fraction: float = 0.1):
        from .visible_adam import VisibleAdam

        self.deltas, self.lr, self.weight_decay, self.final_fraction = deltas, float(lr), float(weight_decay), final_fraction
        self.adam = VisibleAdam([{"params": [deltas.xi], "lr": self.lr, "name": "pose"}], eps=1e-15)

    def set_progress(self, fraction: float) -> None:
        """lr at `fraction` (0..1) of the training steps."""
        f = min(max(float(fraction), 0.0), 1.0)
        self.adam.param_groups[0]["lr"] = self.lr * self.final_fraction ** f

    def step(self, rows: Tensor) -> None:
        xi = self.deltas.xi
        if xi.grad is None:
            return
        if self.weight_decay:
            xi.grad.index_add_(0, rows, self.weight_decay * xi.detach().index_select(0, rows))
        self.adam.step(rows)

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.adam.zero_grad(set_to_none=set_to_none)

    def state_dict(self) -> dict:
        return self.adam.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.adam.load_state_dict(state)


def make_pose_optimizer(deltas: PoseDeltas, lr: float, weight_decay: float) -> PoseOptimizer:
    """The deltas' optimiser (gsplat: lr 1e-5, reg 1e-6 over 30k steps; we train ~100 steps
    per frame, so a larger rate that decays)."""
    return PoseOptimizer(deltas, lr, weight_decay)


def refined_renderer(model, viewmat: Tensor, K: Tensor, width: int, height: int, sh_degree: int,
                     backgrounds: Tensor | None = None) -> Callable[[Tensor], Tensor]:
    """xi -> the image [H,W,3] of the camera [exp(w) | v] viewmat, through `render_refined`
    (the compiled projection; the Gaussians move, the camera stays): what `fit_pose` takes."""
    def render(xi: Tensor) -> Tensor:
        return render_refined(model, viewmat, xi, K, width, height, sh_degree, backgrounds)[0][0]
    return render


def fit_pose(render: Callable[[Tensor], Tensor], viewmat: Tensor, target: Tensor, weight: Tensor,
             steps: int, lr: float) -> tuple[Tensor, float, float]:
    """Fit one camera to a frozen model: minimise the weighted L1 between render(xi) [H,W,3],
    the image of the camera delta_matrix(xi) @ viewmat, and target [H,W,3] over xi [6] by
    Adam. Returns the refined world_to_camera, and the loss before and after. Kept only if
    it lowered the loss. `refined_renderer` makes render for a GaussianModel: with the model
    frozen a step costs about a training step's raster (the PyTorch projection a camera
    gradient would otherwise need cost 1.4-1.5x as much at 99k Gaussians)."""
    xi = torch.zeros(6, requires_grad=True)
    opt = torch.optim.Adam([xi], lr=lr)
    wsum = weight.sum().clamp_min(1.0)

    def loss_of(x: Tensor) -> Tensor:
        return ((render(x) - target).abs().mean(-1) * weight).sum() / wsum

    with torch.no_grad():
        before = float(loss_of(torch.zeros(6)))
    best, best_loss = viewmat.clone(), before
    for _ in range(max(steps, 0)):
        loss = loss_of(xi)
        if float(loss.detach()) < best_loss:  # the loss of the pose this step rendered
            best, best_loss = (delta_matrix(xi) @ viewmat).detach().clone(), float(loss.detach())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        last = float(loss_of(xi))
        if last < best_loss:
            best, best_loss = (delta_matrix(xi) @ viewmat).clone(), last
    return best, before, best_loss
