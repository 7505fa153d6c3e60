"""Rotation-only bundle adjustment (sfm/rotation_ba.py) against an exact panning camera."""
from __future__ import annotations

import numpy as np
import pytest

from dshgs.sfm import rotation_ba as rba

W, H, F_TRUE = 320, 240, 300.0
K_TRUE = np.array([[F_TRUE, 0, 160.0], [0, F_TRUE, 120.0], [0, 0, 1.0]])


def _rot(axis: str, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def _angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(A @ B.T) - 1) / 2, -1, 1))))


def _pan(n: int = 24, noise_px: float = 0.0, gap: int = 5, seed: int = 0):
    """True world_to_camera rotations of a camera panning 2 deg a frame (and tilting), and
    the pixel matches of pairs up to `gap` apart from 3000 directions on the sphere."""
    rng = np.random.default_rng(seed)
    R = [_rot("y", 2.0 * i) @ _rot("x", 0.3 * i) for i in range(n)]
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)

    def project(Ri):
        c = d @ Ri.T @ K_TRUE.T
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = c[:, :2] / c[:, 2:3]
        ok = (c[:, 2] > 0) & (xy[:, 0] > 0) & (xy[:, 0] < W) & (xy[:, 1] > 0) & (xy[:, 1] < H)
        return xy + rng.normal(0, noise_px, xy.shape), ok

    proj = [project(Ri) for Ri in R]
    inliers = {}
    for i in range(n):
        for j in range(i + 1, min(n, i + gap + 1)):
            ok = proj[i][1] & proj[j][1]
            inliers[(i, j)] = (proj[i][0][ok], proj[j][0][ok])
    return R, inliers


def _drifted(R_true: list[np.ndarray], deg_per_frame: float, seed: int = 1) -> list[np.ndarray]:
    """What chaining does: frame 0 exact, then an error that accumulates frame by frame."""
    rng = np.random.default_rng(seed)
    out, err = [], np.eye(3)
    for i, R in enumerate(R_true):
        if i:
            axis = rng.normal(size=3)
            err = rba.rodrigues(np.radians(deg_per_frame) * axis / np.linalg.norm(axis))[0] @ err
        out.append(err @ R @ R_true[0].T)
    return out


def test_exact_matches_give_back_the_rotations_and_the_focal_length():
    R_true, inliers = _pan()
    start = _drifted(R_true, 0.1)
    K = K_TRUE.copy()
    K[0, 0] = K[1, 1] = 1.1 * F_TRUE        # the focal guess 10 % off
    ba = rba.refine_rotations(inliers, K, start, refine_focal=True, loss_px=1.5)
    assert ba.stats["refined"], ba.stats
    assert ba.K[0, 0] == pytest.approx(F_TRUE, rel=1e-6) and ba.K[1, 1] == ba.K[0, 0]
    assert ba.K[0, 2] == 160.0 and ba.K[1, 2] == 120.0   # the principal point is kept
    errs = [_angle_deg(ba.rotations[i], R_true[i] @ R_true[0].T) for i in range(len(R_true))]
    assert max(errs) < 1e-5, errs
    assert max(_angle_deg(s, R_true[i] @ R_true[0].T) for i, s in enumerate(start)) > 0.3  # it had drifted
    assert ba.stats["median_px_after"] < 1e-6 < ba.stats["median_px_before"]


def test_noisy_matches_cut_the_drift_to_the_noise():
    R_true, inliers = _pan(noise_px=0.3)
    start = _drifted(R_true, 0.1)
    K = K_TRUE.copy()
    K[0, 0] = K[1, 1] = 0.93 * F_TRUE
    ba = rba.refine_rotations(inliers, K, start, refine_focal=True)
    before = max(_angle_deg(s, R_true[i] @ R_true[0].T) for i, s in enumerate(start))
    after = max(_angle_deg(r, R_true[i] @ R_true[0].T) for i, r in enumerate(ba.rotations))
    assert after < 0.08 and before > 0.4, (after, before)
    assert ba.K[0, 0] == pytest.approx(F_TRUE, rel=1e-3)
    # what is left is the matching noise (0.3 px in each of the two frames)
    assert ba.stats["median_px_after"] < 0.6 < ba.stats["median_px_before"]


def test_fixed_focal_and_unplaced_frames_are_left_alone():
    R_true, inliers = _pan(n=10)
    start = _drifted(R_true, 0.1)
    start[7] = None                                       # a frame the chain could not place
    K = K_TRUE.copy()
    ba = rba.refine_rotations(inliers, K, start, refine_focal=False)
    assert ba.rotations[7] is None and ba.K[0, 0] == F_TRUE and not ba.stats["focal_refined"]
    assert max(_angle_deg(ba.rotations[i], R_true[i] @ R_true[0].T) for i in range(10) if i != 7) < 1e-5
    one = rba.refine_rotations({}, K, [np.eye(3)], refine_focal=True)
    assert not one.stats["refined"] and one.K[0, 0] == F_TRUE


def test_rodrigues_matches_the_axis_angle_rotation():
    for axis, deg in (("x", 30.0), ("y", -75.0), ("z", 1e-7)):
        e = {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[axis]
        np.testing.assert_allclose(rba.rodrigues(np.radians(deg) * np.array(e, float))[0], _rot(axis, deg),
                                   atol=1e-12)


def test_transfer_jacobian_matches_central_differences():
    rng = np.random.default_rng(5)
    a = rng.uniform([0, 0], [W, H], (6, 2))
    Ri = np.stack([_rot("y", 3.0) @ _rot("x", -1.0)] * 6)
    Rj = np.stack([_rot("y", 7.5) @ _rot("z", 2.0)] * 6)
    f = 310.0
    _, J_i, J_j, J_f = rba.transfer(a, Ri, Rj, f, 160.0, 120.0, jacobian=True)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        Ep, Em = rba.rodrigues(e)[0], rba.rodrigues(-e)[0]
        d_i = (rba.transfer(a, Ep @ Ri, Rj, f, 160.0, 120.0) - rba.transfer(a, Em @ Ri, Rj, f, 160.0, 120.0)) / (2 * h)
        d_j = (rba.transfer(a, Ri, Ep @ Rj, f, 160.0, 120.0) - rba.transfer(a, Ri, Em @ Rj, f, 160.0, 120.0)) / (2 * h)
        np.testing.assert_allclose(J_i[:, :, k], d_i, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(J_j[:, :, k], d_j, rtol=1e-5, atol=1e-4)
    d_f = (rba.transfer(a, Ri, Rj, f * np.exp(h), 160.0, 120.0) - rba.transfer(a, Ri, Rj, f * np.exp(-h), 160.0, 120.0)) / (2 * h)
    np.testing.assert_allclose(J_f, d_f, rtol=1e-5, atol=1e-4)


def test_non_finite_matches_leave_the_chained_rotations_as_they_were():
    R_true, inliers = _pan(n=6)
    start = _drifted(R_true, 0.1)
    a, b = inliers[(0, 1)]
    inliers[(0, 1)] = (np.where(np.arange(len(a))[:, None] == 0, np.nan, a), b)
    ba = rba.refine_rotations(inliers, K_TRUE, start, refine_focal=True)
    assert not ba.stats["refined"] and ba.K[0, 0] == F_TRUE
    assert all(np.array_equal(r, s) for r, s in zip(ba.rotations, start))
