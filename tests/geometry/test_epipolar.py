"""dshgs.geometry.epipolar against synthetic scenes with known R, t, K (float64 references)."""
import numpy as np
import pytest

from dshgs.errors import DshgsError
from dshgs.geometry import epipolar as ep

K = np.array([[500.0, 0.0, 320.0], [0.0, 480.0, 240.0], [0.0, 0.0, 1.0]])


def rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(deg)
    S = ep.skew(axis)
    return np.eye(3) + np.sin(a) * S + (1 - np.cos(a)) * S @ S


def project(X, K_):
    p = X @ K_.T
    return p[:, :2] / p[:, 2:]


def scene(n=400, seed=0, R=None, t=None, K_b=None):
    rng = np.random.default_rng(seed)
    X = rng.uniform([-3, -2, 4], [3, 2, 12], (n, 3))
    R = rot([0.2, 1, 0.1], 4.0) if R is None else R
    t = np.array([0.6, -0.1, 0.25]) if t is None else t
    Kb = K if K_b is None else K_b
    return project(X, K), project(X @ R.T + t, Kb), R, t


def push_off_epipolar_lines(a, b, F, idx, rng, lo=6.0, hi=30.0):
    """Move b[idx] perpendicular to its epipolar line by lo..hi px: certain outliers."""
    b = b.copy()
    lines = np.c_[a[idx], np.ones(len(idx))] @ F.T
    normal = lines[:, :2] / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    b[idx] += normal * rng.uniform(lo, hi, len(idx))[:, None] * rng.choice([-1, 1], len(idx))[:, None]
    return b


def test_skew_and_essential_from_pose():
    v, w = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.7, -1.1])
    np.testing.assert_allclose(ep.skew(v) @ w, np.cross(v, w), atol=1e-15)
    a, b, R, t = scene()
    F = ep.fundamental_from_essential(ep.essential_from_pose(R, t), K)
    # exact projections satisfy the epipolar constraint to float64 precision
    res = np.abs(np.sum(np.c_[b, np.ones(len(b))] * (np.c_[a, np.ones(len(a))] @ F.T), 1))
    assert res.max() < 1e-12
    assert ep.sampson_distance(F, a, b).max() < 1e-9
    with pytest.raises(DshgsError, match="pure rotation"):
        ep.essential_from_pose(R, np.zeros(3))


def test_sampson_distance_rectified_stereo_is_half_the_vertical_disparity_over_sqrt2():
    # R = I, t = x: epipolar lines are the image rows; a vertical offset dy between the
    # two points is split between both images: Sampson distance = |dy| / sqrt(2) when fx = fy.
    Kq = np.array([[400.0, 0, 200], [0, 400.0, 150], [0, 0, 1]])
    F = ep.fundamental_from_essential(ep.essential_from_pose(np.eye(3), [1.0, 0, 0]), Kq)
    a = np.array([[10.0, 20.0], [100.0, 50.0], [250.0, 290.0]])
    dy = np.array([0.0, 3.0, -7.5])
    b = a + np.c_[[5.0, -40.0, 12.0], dy]  # any horizontal disparity
    np.testing.assert_allclose(ep.sampson_distance(F, a, b), np.abs(dy) / np.sqrt(2), atol=1e-9)
    # scale of F does not matter
    np.testing.assert_allclose(ep.sampson_distance(-7.0 * F, a, b), np.abs(dy) / np.sqrt(2),
                               atol=1e-9)


def test_sampson_distance_across_the_image_structure_only():
    """Rectified stereo (epipolar lines = rows). A point on horizontal stripes (measured
    across them, vertically) keeps its vertical offset; on vertical stripes (measured only
    horizontally) the same offset is along the stripes, unmeasured, and shrinks by
    sqrt(floor). The identity gives the plain distance; so does the homography's."""
    Kq = np.array([[400.0, 0, 200], [0, 400.0, 150], [0, 0, 1]])
    F = ep.fundamental_from_essential(ep.essential_from_pose(np.eye(3), [1.0, 0, 0]), Kq)
    a = np.array([[10.0, 20.0], [100.0, 50.0]])
    b = a + np.array([[5.0, 3.0], [-4.0, 3.0]])
    plain = ep.sampson_distance(F, a, b)
    eye = np.broadcast_to(np.eye(2), (2, 2, 2))
    np.testing.assert_allclose(ep.sampson_distance(F, a, b, eye, eye), plain, atol=1e-12)
    q = 0.01
    horizontal_stripes = np.diag([q, 1.0])  # intensity varies along y: y is measured
    vertical_stripes = np.diag([1.0, q])    # varies along x only: y is not
    W = np.stack([horizontal_stripes, vertical_stripes])
    d = ep.sampson_distance(F, a, b, W, W)
    assert d[0] == pytest.approx(plain[0])
    assert d[1] == pytest.approx(plain[1] * np.sqrt(q))
    H = np.eye(3)
    e = ep.homography_transfer_error(H, a, b, W)
    np.testing.assert_allclose(e, [np.hypot(5.0 * np.sqrt(q), 3.0), np.hypot(4.0, 3.0 * np.sqrt(q))])
    np.testing.assert_allclose(ep.homography_transfer_error(H, a, b, eye),
                               ep.homography_transfer_error(H, a, b))
    with pytest.raises(DshgsError, match="infoA"):
        ep.sampson_distance(F, a, b, np.eye(2), None)


@pytest.mark.parametrize("method", ["magsac", "ransac"])
def test_essential_recovers_pose_and_flags_the_outliers(method):
    rng = np.random.default_rng(1)
    a, b, R, t = scene(n=400)
    F_gt = ep.fundamental_from_essential(ep.essential_from_pose(R, t), K)
    bad = rng.choice(len(a), 80, replace=False)
    b = push_off_epipolar_lines(a, b, F_gt, bad, rng)
    b_noisy = b + rng.normal(0, 0.2, b.shape)  # 0.2 px detection noise on every match
    E, inl = ep.estimate_essential(a, b_noisy, K, threshold_px=1.5, method=method)
    assert E.shape == (3, 3)
    assert np.linalg.norm(E) == pytest.approx(np.sqrt(2))
    # E equals the true one up to sign
    E_gt = ep.essential_from_pose(R, t) * np.sqrt(2) / np.linalg.norm(ep.essential_from_pose(R, t))
    assert min(np.abs(E - E_gt).max(), np.abs(E + E_gt).max()) < 0.05
    truth = np.ones(len(a), bool)
    truth[bad] = False
    assert (inl == truth).mean() > 0.99
    assert not inl[bad].any()
    Rr, tr, cheir = ep.relative_pose(E, a, b_noisy, K, inl)
    assert ep.rotation_error_deg(Rr, R) < 0.1
    assert ep.direction_error_deg(tr, t) < 1.0
    assert cheir.sum() >= 0.95 * inl.sum() and not cheir[bad].any()
    assert np.linalg.norm(tr) == pytest.approx(1.0)


def test_essential_with_two_cameras_and_exact_data():
    Kb = np.array([[650.0, 0, 300.5], [0, 640.0, 250.5], [0, 0, 1]])
    a, b, R, t = scene(n=200, K_b=Kb)
    E, inl = ep.estimate_essential(a, b, K, threshold_px=0.5, K_b=Kb)
    assert inl.all()
    R_, t_, _ = ep.relative_pose(E, a, b, K, inl, K_b=Kb)
    assert ep.rotation_error_deg(R_, R) < 1e-4
    assert ep.direction_error_deg(t_, t) < 1e-3
    F = ep.fundamental_from_essential(E, K, Kb)
    assert ep.sampson_distance(F, a, b).max() < 1e-4


def test_essential_is_deterministic():
    rng = np.random.default_rng(3)
    a, b, R, t = scene(n=300, seed=3)
    b = b + rng.normal(0, 0.5, b.shape)
    b[:60] += rng.uniform(-40, 40, (60, 2))
    E1, m1 = ep.estimate_essential(a, b, K, 1.0)
    E2, m2 = ep.estimate_essential(a, b, K, 1.0)
    np.testing.assert_array_equal(E1, E2)
    np.testing.assert_array_equal(m1, m2)


def test_fundamental_uncalibrated():
    rng = np.random.default_rng(4)
    a, b, R, t = scene(n=300, seed=4)
    F_gt = ep.fundamental_from_essential(ep.essential_from_pose(R, t), K)
    bad = rng.choice(len(a), 50, replace=False)
    b = push_off_epipolar_lines(a, b, F_gt, bad, rng)
    F, inl = ep.estimate_fundamental(a, b, threshold_px=1.0)
    assert np.linalg.norm(F) == pytest.approx(1.0)
    assert not inl[bad].any() and inl.sum() >= 245
    good = np.setdiff1d(np.arange(len(a)), bad)
    assert np.median(ep.sampson_distance(F, a[good], b[good])) < 1e-3
    assert min(np.abs(F - F_gt).max(), np.abs(F + F_gt).max()) < 1e-3


def test_homography_of_a_plane_and_of_a_pure_rotation():
    rng = np.random.default_rng(5)
    # points on the plane z = 6 - 0.2 x (normal n, n.X = d) seen by a translating camera
    xy = rng.uniform([-3, -2], [3, 2], (200, 2))
    X = np.c_[xy, 6 - 0.2 * xy[:, 0]]
    n = np.array([0.2, 0.0, 1.0])
    d = 6.0
    R, t = rot([0, 1, 0], 3.0), np.array([0.5, 0.1, 0.2])
    H_gt = K @ (R + np.outer(t, n) / d) @ np.linalg.inv(K)
    H_gt /= H_gt[2, 2]
    a, b = project(X, K), project(X @ R.T + t, K)
    np.testing.assert_allclose(ep.homography_transfer_error(H_gt, a, b), 0, atol=1e-9)
    b[:30] += rng.uniform(8, 30, (30, 2)) * rng.choice([-1, 1], (30, 2))
    H, inl = ep.estimate_homography(a, b, threshold_px=1.0)
    assert H[2, 2] == 1.0
    np.testing.assert_allclose(H, H_gt, rtol=1e-6, atol=1e-6)
    assert not inl[:30].any() and inl[30:].all()
    # a camera that only rotates: every point, at any depth, follows H = K R K^-1
    Xr = rng.uniform([-3, -2, 2], [3, 2, 50], (100, 3))
    H_rot = K @ R @ np.linalg.inv(K)
    Hr, inl_r = ep.estimate_homography(project(Xr, K), project(Xr @ R.T, K), 0.5)
    np.testing.assert_allclose(Hr, H_rot / H_rot[2, 2], rtol=1e-6, atol=1e-6)
    assert inl_r.all()


def test_relative_motion_maps_camera_a_points_to_camera_b():
    rng = np.random.default_rng(6)
    def pose(R, c):  # world_to_camera from rotation and camera centre
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ c
        return T
    Ta, Tb = pose(rot([1, 2, 3], 10), [1.0, 2, 3]), pose(rot([3, -1, 0], 25), [-2.0, 0.5, 4])
    Xw = rng.normal(size=(10, 3))
    xa = Xw @ Ta[:3, :3].T + Ta[:3, 3]
    xb = Xw @ Tb[:3, :3].T + Tb[:3, 3]
    R, t = ep.relative_motion(Ta, Tb)
    np.testing.assert_allclose(xa @ R.T + t, xb, atol=1e-12)


def test_degenerate_and_bad_input():
    a = np.zeros((4, 2))
    E, m = ep.estimate_essential(a, a, K)
    assert E is None and m.shape == (4,) and not m.any()
    F, m = ep.estimate_fundamental(np.zeros((7, 2)), np.zeros((7, 2)))
    assert F is None and not m.any()
    H, m = ep.estimate_homography(np.zeros((3, 2)), np.zeros((3, 2)))
    assert H is None
    with pytest.raises(DshgsError, match="ptsA"):
        ep.estimate_essential(np.zeros((10, 3)), np.zeros((10, 2)), K)
    with pytest.raises(DshgsError, match="equal length"):
        ep.sampson_distance(np.eye(3), np.zeros((10, 2)), np.zeros((9, 2)))
    with pytest.raises(DshgsError, match="method"):
        ep.estimate_essential(np.zeros((10, 2)), np.zeros((10, 2)), K, method="bogus")
    with pytest.raises(DshgsError, match="K"):
        ep.estimate_essential(np.zeros((10, 2)), np.zeros((10, 2)), np.eye(2))
    assert ep.rotation_error_deg(np.eye(3), rot([0, 0, 1], 30)) == pytest.approx(30.0)
    assert ep.direction_error_deg([1, 0, 0], [-2, 0, 0]) == pytest.approx(180.0)
