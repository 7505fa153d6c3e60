"""05's camera refinement (train/pose_opt.py): the rigid motion of the Gaussians that stands
for a refined camera renders exactly what that camera renders, with the same gradient; the
delta's maths against float64 references; a perturbed camera fitted to a frozen model comes
back to the pose that rendered the target; training with pose_opt pulls perturbed cameras
towards the truth."""
import math

import numpy as np
import pytest
import torch

from dshgs.gaussians.model import GaussianModel
from dshgs.raster.projection import quat_to_rotmat
from dshgs.train.pose_opt import (axis_angle_to_matrix, axis_angle_to_quat, delta_matrix, fit_pose,
                                  move_gaussians, refined_renderer, render_refined)

W, H = 64, 48


def _model(seed=0, n=400):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(n, 3, generator=g) * torch.tensor([1.0, 0.7, 0.3]) + torch.tensor([0.0, 0.0, 4.0])
    cols = (torch.rand(n, 3, generator=g) * 255).to(torch.uint8)
    m = GaussianModel.from_points(pts, cols, sh_degree=1, init_opacity=0.6)
    with torch.no_grad():
        m.params["shN"][:] = 0.05 * torch.randn(m.params["shN"].shape, generator=g)
    return m


def _camera():
    K = torch.tensor([[[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]]])
    R = axis_angle_to_matrix(torch.tensor([0.05, -0.1, 0.02], dtype=torch.float64)).float()
    V = torch.eye(4)
    V[:3, :3], V[:3, 3] = R, torch.tensor([0.1, -0.05, 0.2])
    return V, K


def _skew(w):
    return torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], dtype=torch.float64)


@pytest.mark.parametrize("w", [[0.3, -0.2, 0.5], [1e-5, 2e-6, -3e-6], [0.0, 0.0, 0.0], [2.0, 1.0, -1.5]])
def test_axis_angle_matches_the_matrix_exponential_and_the_quaternion(w):
    w = torch.tensor(w, dtype=torch.float64)
    ref = torch.linalg.matrix_exp(_skew(w))
    assert torch.allclose(axis_angle_to_matrix(w), ref, atol=1e-12)
    q = axis_angle_to_quat(w)
    assert float(q.norm()) == pytest.approx(1.0, abs=1e-12)
    assert torch.allclose(quat_to_rotmat(q[None])[0], ref, atol=1e-12)


def test_axis_angle_gradient_is_finite_at_zero():
    w = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    axis_angle_to_matrix(w)[0, 1].backward()
    assert torch.isfinite(w.grad).all() and w.grad[2] == pytest.approx(-1.0)  # d R01 / d wz = -1


def test_moved_gaussians_render_as_the_refined_camera_with_its_gradient():
    m, (V, K) = _model(), _camera()
    xi0 = torch.tensor([0.02, -0.01, 0.03, 0.01, -0.02, 0.015])
    # reference: the refined camera itself (the PyTorch projection gives camera gradients)
    xi_a = xi0.clone().requires_grad_()
    ref, _, _ = m.render((delta_matrix(xi_a) @ V)[None], K, W, H, sh_degree=1)
    xi_b = xi0.clone().requires_grad_()
    out, _, _ = render_refined(m, V, xi_b, K, W, H, 1)  # the compiled projection
    assert float((out - ref).detach().abs().max()) < 1e-4  # compiled vs PyTorch projection
    target = torch.rand(ref.shape, generator=torch.Generator().manual_seed(1))
    ((ref - target) ** 2).sum().backward()
    ((out - target) ** 2).sum().backward()
    assert torch.allclose(xi_b.grad, xi_a.grad, rtol=2e-3, atol=1e-3 * float(xi_a.grad.abs().max()))


def test_a_zero_delta_renders_what_the_camera_renders():
    m, (V, K) = _model(), _camera()
    means, quats = move_gaussians(m.means, m.params["quats"], V, torch.zeros(6))
    assert torch.allclose(means, m.means, atol=1e-6) and torch.equal(quats, m.params["quats"])
    a, _, _ = render_refined(m, V, torch.zeros(6), K, W, H, 1)
    b, _, _ = m.render(V[None], K, W, H, sh_degree=1)
    assert float((a - b).detach().abs().max()) < 1e-5


def test_fit_pose_brings_a_perturbed_camera_back_to_the_one_that_rendered_the_target():
    torch.set_num_threads(1)
    m, (V, K) = _model(), _camera()
    for p in m.params.values():
        p.requires_grad_(False)

    with torch.no_grad():
        target = m.render(V[None], K, W, H, sh_degree=1)[0][0]
    start = delta_matrix(torch.tensor([0.03, 0.02, -0.02, 0.006, -0.008, 0.004])) @ V  # ~0.6 deg, 0.04 units
    render = refined_renderer(m, start, K, W, H, 1)   # 05's: the Gaussians move, the camera stays
    fitted, before, after = fit_pose(render, start, target, torch.ones(H, W), steps=150, lr=2e-3)

    def error(T):
        D = T.double() @ torch.linalg.inv(V.double())
        ang = math.degrees(math.acos(min(1.0, (float(torch.trace(D[:3, :3])) - 1) / 2)))
        return ang, float(D[:3, 3].norm())

    a0, t0 = error(start)
    a1, t1 = error(fitted)
    assert after < 0.3 * before, (before, after)
    assert a1 < 0.25 * a0 and t1 < 0.25 * t0, ((a0, t0), (a1, t1))


def test_a_frozen_model_fits_the_same_pose_and_gets_its_gradient_flags_back():
    # 05 fits the cameras it did not train on with the model frozen (static.run.frozen): only
    # the pose is optimised, so the fit must be the one a model tracking gradients gives
    from dshgs.static.run import frozen

    torch.set_num_threads(1)
    m, (V, K) = _model(), _camera()
    m.params["quats"].requires_grad_(False)  # a mixed state, to check that each flag comes back

    with torch.no_grad():
        target = m.render(V[None], K, W, H, sh_degree=1)[0][0]
    start = delta_matrix(torch.tensor([0.02, -0.01, 0.01, 0.004, 0.003, -0.005])) @ V
    render = refined_renderer(m, start, K, W, H, 1)
    live, b0, a0 = fit_pose(render, start, target, torch.ones(H, W), steps=12, lr=2e-3)
    with frozen(m):
        assert not any(p.requires_grad for p in m.params.values())
        held, b1, a1 = fit_pose(render, start, target, torch.ones(H, W), steps=12, lr=2e-3)
    assert torch.equal(live, held) and (b0, a0) == (b1, a1)
    assert a1 < b1   # the fit did move towards the target

    # the camera-gradient path (PyTorch projection, the camera moves) fits nearly the same pose:
    # the refined renderer drops only the SH colours' pull on the camera centre
    def by_camera(xi):
        return m.render((delta_matrix(xi) @ start)[None], K, W, H, sh_degree=1)[0][0]

    with frozen(m):
        other, b2, a2 = fit_pose(by_camera, start, target, torch.ones(H, W), steps=12, lr=2e-3)
    assert b2 == pytest.approx(b1, rel=1e-5) and a2 == pytest.approx(a1, rel=1e-3), (a1, a2)
    assert float((other - held).abs().max()) < 1e-4
    assert {k: p.requires_grad for k, p in m.params.items()} == {
        "means": True, "quats": False, "scales": True, "opacities": True, "sh0": True, "shN": True}


def test_training_with_pose_opt_pulls_perturbed_cameras_towards_the_truth(tmp_path):
    """The cameras of a static scene, each off by ~0.3 degrees and ~0.005 scene units (no common
    motion of the world: that is the gauge), are
    trained with the Gaussians: how far the scene's points land from where the true
    cameras see them (pixels) must shrink. Pixels, not angles: a small rotation and a
    small translation trade against each other for a distant scene."""
    from dshgs import synth
    from dshgs.static.config import StaticConfig
    from dshgs.static.train import TrainData, train_static
    from dshgs.synth.oracle import sfm_from_scene
    from dshgs.train.cameras import load_cameras, read_normalization
    from dshgs.artifacts import read_points
    from dshgs.train.inputs import load_frames, static_weights

    torch.set_num_threads(1)
    w, h, n = 128, 72, 6
    scene = synth.generate("still", tmp_path / "scene", frames=n, size=(w, h), seed=2)
    sfm = sfm_from_scene(scene, tmp_path / "04", n_points=2000, seed=0)
    norm = read_normalization(sfm / "normalization.json")
    frames = sorted((scene / "frames").glob("*.png"))
    cams = load_cameras(sfm / "cameras.json", norm, n)
    truth = cams.viewmats.clone()
    g = torch.Generator().manual_seed(5)
    noise = torch.cat([0.005 * torch.randn(n, 3, generator=g), 0.005 * torch.randn(n, 3, generator=g)], 1)
    # errors with no common rigid motion of the world, as after a bundle adjustment (05 keeps
    # the cameras' mean motion where 04 put it: PoseDeltas.remove_mean_motion)
    from dshgs.train.pose_opt import PoseDeltas
    zero_mean = PoseDeltas(n)
    zero_mean.xi.data.copy_(noise)
    zero_mean.remove_mean_motion(truth, torch.arange(n))
    noise = zero_mean.xi.detach().clone()
    cams.viewmats = delta_matrix(noise) @ truth
    images = load_frames(frames, cams.frame_ids, w, h)
    weights, _ = static_weights(None, cams.frame_ids, (w, h), w, h, 0)
    xyz, rgb = read_points(sfm / "sparse")
    pts = torch.from_numpy(norm.apply(xyz)).float()
    data = TrainData(images, weights.bool(), cams, list(range(n)), [])
    cfg = StaticConfig(iterations=300, steps_per_frame=0, densify_start=50, densify_every=50, sh_degree=0,
                       eval_every=0, pose_opt=True, pose_lr=5e-4, seed=0)
    res = train_static(data, pts.numpy(), rgb, cfg)
    refined = res.poses.refined(cams.viewmats)

    def pixel_error(Vs):
        def proj(V):
            p = pts @ V[:3, :3].T + V[:3, 3]
            uv = p @ cams.Ks[0].T
            return uv[:, :2] / uv[:, 2:], p[:, 2] > 0.05
        errs = []
        for k in range(n):
            (a, fa), (b, fb) = proj(Vs[k]), proj(truth[k])
            errs.append(float((a - b)[fa & fb].norm(dim=-1).median()))
        return float(np.mean(errs))

    e0, e1 = pixel_error(cams.viewmats), pixel_error(refined)
    print(f"median reprojection offset from the true cameras: {e0:.3f} px -> {e1:.3f} px")
    assert e0 > 0.5 and e1 < 0.7 * e0, (e0, e1)  # measured 1.070 -> 0.485 px


def _log_rotation(R):
    """Axis-angle of a rotation matrix (float64, angle < pi)."""
    ang = math.acos(max(-1.0, min(1.0, (float(torch.trace(R)) - 1) / 2)))
    if ang < 1e-12:
        return torch.zeros(3, dtype=R.dtype)
    return ang / (2 * math.sin(ang)) * torch.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])


def test_remove_mean_motion_takes_out_a_rigid_motion_of_the_world_and_keeps_the_rest():
    from dshgs.train.pose_opt import PoseDeltas

    g = torch.Generator().manual_seed(0)
    n = 7
    Vs = torch.stack([delta_matrix(torch.cat([torch.randn(3, generator=g), 0.5 * torch.randn(3, generator=g)])
                                   .double()) for _ in range(n)])
    G = delta_matrix(torch.tensor([2e-3, -1e-3, 3e-3, 1e-3, 2e-3, -1.5e-3], dtype=torch.float64))
    own = 1e-3 * torch.randn(n, 6, generator=g, dtype=torch.float64)
    own[0] = 0
    deltas = PoseDeltas(n).double()
    for i in range(n):  # camera i moved by the world motion G, and by its own delta
        D = delta_matrix(own[i]) @ Vs[i] @ G @ torch.linalg.inv(Vs[i])
        deltas.xi.data[i] = torch.cat([D[:3, 3], _log_rotation(D[:3, :3])])
    deltas.remove_mean_motion(Vs, torch.arange(n))
    # what is left is each camera's own delta less their mean world motion: G is gone
    ref = PoseDeltas(n).double()
    ref.xi.data.copy_(own)
    ref.remove_mean_motion(Vs, torch.arange(n))
    assert float((deltas.xi - ref.xi).detach().abs().max()) < 2e-5   # first order: the rest is O(|G| |own|)
    assert float(ref.xi.detach().abs().max()) > 5e-4                 # the cameras' own motion is kept
