"""The rigid layer (gaussians4d/rigid.py): posed Gaussians against a float64 reference, the
band-1 SH rotation against the SH evaluated in the object's frame, interpolation between
frames, and the npz / normalisation round trips."""
import math

import numpy as np
import torch

from dshgs.gaussians4d.rigid import RigidLayer, rotate_sh_band1
from dshgs.raster.sh import eval_sh
from dshgs.train.pose_opt import axis_angle_to_matrix


def _layer(n=50, F=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    P = torch.eye(4).repeat(2, F, 1, 1)
    for o in range(2):
        for f in range(F):
            P[o, f, :3, :3] = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 0.4 * f + o]))
            P[o, f, :3, 3] = torch.tensor([0.5 * f, -0.2 * o, 1.0])
    present = torch.ones(2, F, dtype=torch.bool)
    present[1, 0] = False
    layer = RigidLayer.from_points([7, 9], P, present, torch.randn(n, 3, generator=g),
                                   torch.arange(n) % 2, torch.rand(n, 3, generator=g), torch.full((n,), 0.05))
    layer.params["sh"][:, 1:] = 0.3 * torch.randn(n, 3, 3, generator=g)
    layer.params["quats"] = torch.randn(n, 4, generator=g)
    layer.params["log_scales"] = torch.randn(n, 3, generator=g) * 0.3 - 2
    layer.params["pose_rot"] = 0.05 * torch.randn(F, 2, 3, generator=g)
    layer.params["pose_trans"] = 0.05 * torch.randn(F, 2, 3, generator=g)
    return layer


def test_band1_rotation_equals_evaluation_in_object_frame():
    g = torch.Generator().manual_seed(1)
    sh = torch.randn(20, 4, 3, generator=g, dtype=torch.float64)
    R = axis_angle_to_matrix(torch.randn(20, 3, generator=g, dtype=torch.float64))
    d = torch.randn(20, 3, generator=g, dtype=torch.float64)
    world = eval_sh(1, rotate_sh_band1(sh, R), d)
    obj = eval_sh(1, sh, (R.transpose(1, 2) @ d[..., None])[..., 0])
    assert torch.allclose(world, obj, atol=1e-12)


def test_posed_gaussians_match_float64_reference():
    layer = _layer()
    f = 2
    s = layer.at_frame(f)
    assert len(s["index"]) == len(layer)
    p = {k: v.double() for k, v in layer.params.items()}
    R = axis_angle_to_matrix(p["pose_rot"][f]) @ layer.base_rot[:, f].double()
    T = layer.base_trans[:, f].double() + p["pose_trans"][f]
    o = layer.object
    ref = (R[o] @ p["means"][..., None])[..., 0] + T[o]
    assert torch.allclose(s["means"].double(), ref, atol=1e-5)
    q = p["quats"] / p["quats"].norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    Rq = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                      2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                      2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(-1, 3, 3)
    M = R[o] @ Rq @ torch.diag_embed(p["log_scales"].exp())
    assert torch.allclose(s["covars"].double(), M @ M.transpose(1, 2), atol=1e-6)
    # object 1 is absent at frame 0: only object 0's rows are drawn
    s0 = layer.at_frame(0)
    assert set(layer.object[s0["index"]].tolist()) == {0}


def test_interpolated_pose_halfway():
    P = torch.eye(4).repeat(1, 2, 1, 1)
    P[0, 1, :3, :3] = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2]))
    P[0, 1, :3, 3] = torch.tensor([2.0, 0.0, 0.0])
    layer = RigidLayer.from_points([1], P, torch.ones(1, 2, dtype=torch.bool), torch.tensor([[1.0, 0, 0]]),
                                   torch.zeros(1), torch.rand(1, 3), torch.full((1,), 0.1))
    m = layer.at_time(0.5)["means"][0]
    ref = torch.tensor([math.cos(math.pi / 4) + 1.0, math.sin(math.pi / 4), 0.0])
    assert torch.allclose(m, ref, atol=1e-5)
    assert torch.allclose(layer.at_time(1.0)["means"][0], torch.tensor([2.0, 1.0, 0.0]), atol=1e-5)


def test_npz_and_normalisation_round_trips():
    layer = _layer()
    back = RigidLayer.from_npz(layer.to_npz(), layer.n_frames)
    for f in range(layer.n_frames):
        a, b = layer.at_frame(f), back.at_frame(f)
        assert torch.equal(a["index"], b["index"])
        assert torch.allclose(a["means"], b["means"], atol=1e-5)
        assert torch.allclose(a["sh"], b["sh"], atol=1e-5)
    c, s = np.array([0.3, -1.0, 2.0]), 0.25
    norm = layer.transformed(c, s)
    world = norm.transformed(-c * s, 1 / s)
    a, n, w = layer.at_frame(3), norm.at_frame(3), world.at_frame(3)
    ct = torch.as_tensor(c, dtype=torch.float32)
    assert torch.allclose(n["means"], (a["means"] - ct) * s, atol=1e-5)
    assert torch.allclose(n["covars"], a["covars"] * s * s, atol=1e-6)
    assert torch.allclose(w["means"], a["means"], atol=1e-4)
    assert RigidLayer.from_npz({}, 5).n_frames == 5


def test_smoothness_is_zero_for_linear_corrections_only():
    layer = _layer(F=6)
    f = torch.arange(6, dtype=torch.float32)[:, None, None]
    layer.params["pose_rot"] = 0.01 * f.expand(6, 2, 3).clone()
    layer.params["pose_trans"] = (0.2 - 0.03 * f).expand(6, 2, 3).clone()
    assert float(layer.smoothness()) < 1e-10
    layer.params["pose_trans"][3, 0, 0] += 0.1
    # the kink at frame 3 enters the triples centred on 2, 3 and 4: 0.1^2 (1 + 4 + 1)
    assert abs(float(layer.smoothness()) - 0.06) < 1e-6
    assert abs(float(layer.smoothness(3)) - 0.06) < 1e-6 and float(layer.smoothness(0)) < 1e-10
    # object 1 is absent at frame 0: the triple (0, 1, 2) holds object 0 only
    assert layer.pose_rows(0).tolist() == [0, 1, 2] and layer.pose_rows(5).tolist() == [3, 4, 5]
