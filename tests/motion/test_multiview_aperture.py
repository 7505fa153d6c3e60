"""The aperture weights of the motion test (motion/multiview/aperture.py) and the weighted triangulation
(motion/multiview/triangulate.py, info=): against closed forms and exact synthetic tracks."""
from __future__ import annotations

import numpy as np
import pytest

from dshgs.motion.multiview.aperture import aperture_weights, normalised_weight, structure_tensor
from dshgs.motion.multiview.triangulate import triangulate
from test_multiview_verify import F, K, _poses, _project


def test_weight_of_stripes_measures_only_across_them_and_a_corner_everything():
    # S of a pure x gradient (vertical stripes): measured along x only
    W = normalised_weight(np.array([4.0, 0.0, 0.0]), floor=0.01)
    np.testing.assert_allclose(W, np.diag([1.0, 0.01]) * 2 / 1.01, atol=1e-12)   # trace 2
    # stripes at 30 degrees: eigenvector (cos, sin) with eigenvalue 1, the other the floor
    th = np.deg2rad(30.0)
    e = np.array([np.cos(th), np.sin(th)])
    S = 2.5 * np.outer(e, e) + 0.05 * np.eye(2)   # lambda 2.55 and 0.05
    W = normalised_weight(np.array([S[0, 0], S[0, 1], S[1, 1]]), floor=0.01)
    lam, vec = np.linalg.eigh(W)
    q = 0.05 / 2.55
    np.testing.assert_allclose(lam, np.array([q, 1.0]) * 2 / (1 + q), rtol=1e-9)
    assert abs(abs(vec[:, 1] @ e) - 1) < 1e-9
    # a corner (isotropic) and a flat patch: the identity
    np.testing.assert_allclose(normalised_weight(np.array([3.0, 0.0, 3.0])), np.eye(2), atol=1e-12)
    np.testing.assert_allclose(normalised_weight(np.zeros(3)), np.eye(2), atol=1e-12)


def test_structure_tensor_of_an_image_of_stripes():
    """Stripes varying along x only: Sxy = Syy = 0 inside, so the weight is diag(1, floor)."""
    x = np.arange(96)
    img = np.tile((127 + 100 * np.sin(2 * np.pi * x / 12.0))[None], (64, 1)).astype(np.uint8)
    S = structure_tensor(img, 2.0)
    inner = S[10:-10, 10:-10]
    assert inner[..., 0].mean() > 1e-3
    assert np.abs(inner[..., 1]).max() < 1e-6 * inner[..., 0].mean() + 1e-9
    assert np.abs(inner[..., 2]).max() < 1e-6 * inner[..., 0].mean() + 1e-9
    xy = np.array([[[40.5, 30.5], [np.nan, np.nan]]])
    W = aperture_weights(xy, np.array([[0, -1]]), lambda f: img, 2.0, floor=0.01)
    np.testing.assert_allclose(W[0, 0], np.diag([1.0, 0.01]) * 2 / 1.01, atol=1e-6)
    np.testing.assert_allclose(W[0, 1], np.eye(2))   # absent observation: the identity


def _tracks(n_views=5, seed=0):
    poses = _poses(n_views)
    rng = np.random.default_rng(seed)
    X = rng.uniform([-2, -1, 4], [2, 1, 9], size=(40, 3))
    obs = np.stack([_project(poses[t], X)[0] for t in range(n_views)], axis=1)
    Ts = np.stack([poses[t] for t in range(n_views)])[None].repeat(len(X), 0)
    return X, obs, Ts, np.ones((len(X), n_views), bool), rng


def test_identity_weights_are_the_unweighted_fit():
    X, obs, Ts, valid, rng = _tracks()
    noisy = obs + rng.normal(0, 0.5, obs.shape)
    a = triangulate((noisy - K[:2, 2]) / F, valid, Ts[..., :3, :3], Ts[..., :3, 3], F)
    eye = np.broadcast_to(np.eye(2), valid.shape + (2, 2))
    b = triangulate((noisy - K[:2, 2]) / F, valid, Ts[..., :3, :3], Ts[..., :3, 3], F, info=eye)
    np.testing.assert_allclose(b.X, a.X, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.residual_px, a.residual_px, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("floor", [1e-6, 0.01])
def test_matches_sliding_along_stripes_are_no_evidence_of_motion(floor):
    """A static point on stripes whose matches slid 3 px along them in every view: the
    isotropic residual reads pixels (a mover, to the reprojection test); weighted by the
    stripes' W it is the floor's share of the slide (sqrt(floor) x ~3 px), and across the stripes
    the point is still pinned."""
    X, obs, Ts, valid, rng = _tracks()
    N, L = valid.shape
    ang = rng.uniform(0, np.pi, (N, L))                      # each view's stripe direction
    along = np.stack([np.cos(ang), np.sin(ang)], -1)
    slid = obs + rng.choice([-3.0, 3.0], (N, L))[..., None] * along
    across = np.stack([-along[..., 1], along[..., 0]], -1)
    info = np.einsum("nla,nlb->nlab", across, across) + floor * np.einsum("nla,nlb->nlab", along, along)
    rays = (slid - K[:2, 2]) / F
    iso = triangulate(rays, valid, Ts[..., :3, :3], Ts[..., :3, 3], F)
    wtd = triangulate(rays, valid, Ts[..., :3, :3], Ts[..., :3, 3], F, info=info)
    assert np.median(iso.rms_px) > 1.0, np.median(iso.rms_px)   # measured ~2 px
    assert np.max(wtd.rms_px) < 3.5 * np.sqrt(floor) + 1e-6, np.max(wtd.rms_px)
    # with one stripe direction per view, five views still fix the point in 3D
    if floor >= 0.01:
        err = np.linalg.norm(wtd.X - X, axis=1) / np.linalg.norm(X, axis=1)
        assert np.median(err) < 0.02, np.median(err)


def test_a_point_moving_across_the_stripes_still_fails():
    """Motion measured by the structure is seen in full: the camera dollies along x, so a
    point moving along y leaves the epipolar lines along y; on horizontal stripes (measured
    along y) its residual keeps most of the isotropic one (pixels: a mover)."""
    X, obs, Ts, valid, _ = _tracks()
    poses = _poses(5)
    Xm = np.stack([X[0] + np.array([0.0, 0.15 * t, 0.0]) for t in range(5)])
    om = np.stack([_project(poses[t], Xm[t:t + 1])[0][0] for t in range(5)])[None]
    rays = (om - K[:2, 2]) / F
    info = np.broadcast_to(np.diag([0.01, 1.0]), (1, 5, 2, 2))
    iso = triangulate(rays, valid[:1], Ts[:1, :, :3, :3], Ts[:1, :, :3, 3], F)
    fm = triangulate(rays, valid[:1], Ts[:1, :, :3, :3], Ts[:1, :, :3, 3], F, info=info)
    assert iso.rms_px[0] > 2.0 and fm.rms_px[0] > 0.8 * iso.rms_px[0], (iso.rms_px, fm.rms_px)
