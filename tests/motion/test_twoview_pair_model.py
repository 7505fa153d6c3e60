"""Background model choice on synthetic point sets with known motion."""
import numpy as np
import pytest

from dshgs.motion.twoview import fit_pair_model

K = np.array([[300.0, 0, 320], [0, 300.0, 240], [0, 0, 1]])


def _scene(R, t, n=400, seed=0):
    rng = np.random.default_rng(seed)
    x = np.c_[rng.uniform(20, 620, n), rng.uniform(20, 460, n)]
    z = rng.uniform(2.0, 12.0, n)
    X = np.c_[(x - K[:2, 2]) / K[0, 0] * z[:, None], z]
    Xb = X @ R.T + t
    xb = Xb[:, :2] / Xb[:, 2:3] * K[0, 0] + K[:2, 2]
    return x, xb, rng


def _yaw(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def test_pure_rotation_takes_the_homography_path_and_flags_movers():
    a, b, rng = _scene(_yaw(4.0), np.zeros(3))
    b = b + rng.normal(0, 0.2, b.shape)
    movers = np.arange(0, 400, 5)  # 80 matches of a moving thing: 12 px off
    b[movers] += np.array([9.0, 7.0])
    m = fit_pair_model(a, b, K, threshold_px=1.5)
    assert m.kind == "homography"
    assert "rotation" in m.reason
    static = np.setdiff1d(np.arange(400), movers)
    assert m.consistent[static].mean() > 0.97
    assert m.consistent[movers].mean() == 0.0


def test_fixed_camera_is_reported_as_such():
    a, b, rng = _scene(np.eye(3), np.zeros(3))
    b = b + rng.normal(0, 0.1, b.shape)
    b[:100] += np.array([6.0, 0.0])
    m = fit_pair_model(a, b, K, threshold_px=1.5)
    assert m.kind == "homography" and "fixed camera" in m.reason
    assert m.consistent[:100].sum() == 0 and m.consistent[100:].mean() > 0.99


def test_translation_with_depth_takes_the_essential_path():
    a, b, rng = _scene(_yaw(2.0), np.array([0.4, 0.05, 0.1]))
    b = b + rng.normal(0, 0.2, b.shape)
    movers = np.arange(0, 400, 8)  # moved across their epipolar lines (vertical, t ~ x axis)
    b[movers] += np.array([0.0, 10.0])
    m = fit_pair_model(a, b, K, threshold_px=1.5)
    assert m.kind == "essential", m.reason
    static = np.setdiff1d(np.arange(400), movers)
    assert m.consistent[static].mean() > 0.97
    assert m.consistent[movers].mean() < 0.1
    # without K, the fundamental matrix does the same job
    f = fit_pair_model(a, b, None, threshold_px=1.5)
    assert f.kind == "fundamental"
    assert f.consistent[static].mean() > 0.95 and f.consistent[movers].mean() < 0.15


def test_too_few_matches_is_unusable_not_guessed():
    a, b, _ = _scene(_yaw(2.0), np.array([0.4, 0.0, 0.0]), n=12)
    m = fit_pair_model(a, b, K, min_matches=30)
    assert m.kind == "unusable" and not m.consistent.any() and "too few" in m.reason


def test_parallax_quantile_tolerates_static_parallax_on_homography_pairs():
    """A small translation in a deep scene, forced onto the homography path: the static
    parallax (median 1.1 px, 90th percentile 2.5 px here) fails the default threshold for a
    quarter of the static matches; under parallax_quantile the threshold follows 1.5 x the
    70th percentile of all residuals (2.3 px), so 89 % pass, and a 25 px mover still not."""
    a, b, rng = _scene(_yaw(3.0), np.array([0.05, 0.0, 0.0]), n=600)
    b = b + rng.normal(0, 0.1, b.shape)
    movers = np.arange(0, 600, 10)
    b[movers] += np.array([20.0, 15.0])
    kw = dict(threshold_px=1.5, homography_explains=0.01)  # force the homography path
    plain = fit_pair_model(a, b, K, **kw)
    tol = fit_pair_model(a, b, K, parallax_quantile=0.7, **kw)
    static = np.setdiff1d(np.arange(600), movers)
    assert plain.kind == tol.kind == "homography"
    h = tol.residual_px[np.isfinite(tol.residual_px)]
    assert abs(tol.stats["threshold_px"] - 1.5 * np.quantile(h, 0.7)) < 1e-9
    assert plain.consistent[static].mean() < 0.8 and tol.consistent[static].mean() > 0.85
    assert tol.consistent[movers].sum() == 0


def test_motion_bins_only_widen_where_the_image_moves_most():
    """Static matches whose noise grows with their image motion (a dense matcher on the
    near floor): with one threshold the fastest ones are called inconsistent; a threshold
    per motion bin, never under the pair's, accepts them and still rejects the movers."""
    a, b, rng = _scene(_yaw(2.0), np.array([0.4, 0.05, 0.1]), n=2000)
    disp = np.linalg.norm(b - a, axis=1)
    fast = disp > np.quantile(disp, 0.8)
    b = b + rng.normal(0, 1, b.shape) * np.where(fast, 0.4, 0.05)[:, None]
    movers = np.arange(0, 2000, 10)
    b[movers] += np.array([0.0, 10.0])
    static = np.setdiff1d(np.arange(2000), movers)
    one = fit_pair_model(a, b, K, threshold_px=1.5)
    binned = fit_pair_model(a, b, K, threshold_px=1.5, motion_bins=5)
    assert one.kind == binned.kind == "essential"
    rows = binned.stats["threshold_px_by_motion"]
    assert len(rows) == 5 and min(r["threshold_px"] for r in rows) >= binned.stats["threshold_px"]
    fs = np.intersect1d(static, np.flatnonzero(fast))
    assert binned.consistent[fs].mean() > one.consistent[fs].mean() + 0.1
    assert binned.consistent[static].mean() >= one.consistent[static].mean()
    assert binned.consistent[movers].mean() < 0.1
