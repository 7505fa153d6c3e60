"""Evaluation metrics and `evaluate()` against hand-computed values on tiny arrays."""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from dshgs.errors import DshgsError
from dshgs.eval import (
    boundary_f, boundary_prf, evaluate, format_table, jaccard, pose_errors, psnr, seg2bmap,
    ssim, umeyama_sim3, write_json,
)
from dshgs.eval.metrics import boundary_tolerance_px, ssim_map


# --------------------------------------------------------------------------- helpers
def square(h, w, y0, y1, x0, x1):
    m = np.zeros((h, w), bool)
    m[y0:y1, x0:x1] = True
    return m


def rot(axis, deg):
    """Rodrigues rotation [3,3] about `axis` by `deg` degrees."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * k + (1 - math.cos(t)) * k @ k


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def w2c(r, centre):
    """world_to_camera 4x4 from rotation R and camera centre c (t = -R c)."""
    p = np.eye(4)
    p[:3, :3] = r
    p[:3, 3] = -r @ np.asarray(centre, float)
    return p


def trajectory(rng, n=8):
    """Cameras on a non-planar arc, each with a different random orientation."""
    ang = np.linspace(0, 1.5, n)
    centres = np.stack([3 * np.cos(ang), 3 * np.sin(ang), 0.5 * ang**2], axis=1)
    return [w2c(random_rotation(rng), c) for c in centres]


def apply_sim3(poses, s, q, u):
    """The same cameras in the world X' = s Q X + u (est = Sim3 of GT; inverse maps back)."""
    out = []
    for p in poses:
        r, t = p[:3, :3], p[:3, 3]
        e = np.eye(4)
        e[:3, :3] = r @ q.T
        e[:3, 3] = s * t - r @ q.T @ u
        out.append(e)
    return out


def ssim_direct(a, b, mask=None):
    """Independent float64 SSIM: explicit 11x11 Gaussian window at every valid pixel."""
    a = np.atleast_3d(np.asarray(a, np.float64))
    b = np.atleast_3d(np.asarray(b, np.float64))
    x = np.arange(-5, 6)
    g2 = np.exp(-(x[:, None] ** 2 + x[None, :] ** 2) / (2 * 1.5**2))
    g2 /= g2.sum()
    c1, c2 = 0.01**2, 0.03**2
    h, w = a.shape[:2]
    vals = []
    for y in range(5, h - 5):
        for xx in range(5, w - 5):
            if mask is not None and not mask[y, xx]:
                continue
            per_c = []
            for c in range(a.shape[2]):
                pa = a[y - 5 : y + 6, xx - 5 : xx + 6, c]
                pb = b[y - 5 : y + 6, xx - 5 : xx + 6, c]
                ma, mb = (g2 * pa).sum(), (g2 * pb).sum()
                va = (g2 * (pa - ma) ** 2).sum()
                vb = (g2 * (pb - mb) ** 2).sum()
                cab = (g2 * (pa - ma) * (pb - mb)).sum()
                per_c.append(((2 * ma * mb + c1) * (2 * cab + c2)) / ((ma**2 + mb**2 + c1) * (va + vb + c2)))
            vals.append(np.mean(per_c))
    return float(np.mean(vals))


# --------------------------------------------------------------------------- J
def test_jaccard_4x4_hand_values():
    pred = square(4, 4, 0, 2, 0, 2)  # 4 pixels
    gt = square(4, 4, 0, 2, 1, 3)  # 4 pixels, 2 shared -> 2 / 6
    assert jaccard(pred, gt) == pytest.approx(1 / 3, abs=1e-15)
    assert jaccard(gt, gt) == 1.0
    assert jaccard(np.zeros((4, 4)), gt) == 0.0
    assert jaccard(np.zeros((4, 4)), np.zeros((4, 4))) == 1.0  # DAVIS: both empty
    assert jaccard((pred * 255).astype(np.uint8), gt) == pytest.approx(1 / 3)  # 0/255 masks
    with pytest.raises(DshgsError):
        jaccard(np.zeros((4, 4)), np.zeros((4, 5)))


def test_instance_oracle_picks_the_ids_mostly_inside_the_ground_truth():
    from dshgs.eval.metrics import instance_oracle

    ids = np.array([[1, 1, 2, 2],
                    [1, 1, 2, 2],
                    [3, 3, 0, 0],
                    [3, 3, 0, 0]])
    gt = np.zeros((4, 4), bool)
    gt[:2, :2] = True        # id 1 wholly inside
    gt[0, 2:] = True         # id 2: 2 of 4 pixels, not more than half
    gt[2:, 0] = True
    gt[2, 1] = True          # id 3: 3 of 4
    gt[3, 3] = True          # id 0 (no instance) is never picked
    want = np.isin(ids, [1, 3])
    np.testing.assert_array_equal(instance_oracle(ids, gt), want)
    # an id map at half the size is resized, nearest, to the ground truth's
    big = np.kron(gt, np.ones((2, 2), bool))
    np.testing.assert_array_equal(instance_oracle(ids, big), np.kron(want, np.ones((2, 2), bool)))


# --------------------------------------------------------------------------- F
def test_seg2bmap_square_boundary_is_offset_towards_origin():
    # 2x2 square at rows 1-2, cols 1-2: boundary = 3x3 ring at rows 0-2, cols 0-2.
    b = seg2bmap(square(6, 6, 1, 3, 1, 3))
    expected = square(6, 6, 0, 3, 0, 3)
    expected[1, 1] = False
    np.testing.assert_array_equal(b, expected)
    # The image border is not a boundary: a mask touching the right, top and bottom
    # edges has its boundary only in the column left of it.
    b = seg2bmap(square(6, 6, 0, 6, 3, 6))
    np.testing.assert_array_equal(b, square(6, 6, 0, 6, 2, 3))


def test_boundary_f_shifted_square_by_hand():
    gt = square(6, 6, 1, 3, 1, 3)
    shift1 = square(6, 6, 1, 3, 2, 4)
    shift2 = square(6, 6, 1, 3, 3, 5)
    # tolerance 0: 4 of the 8 ring pixels coincide in each direction -> P = R = 0.5
    assert boundary_prf(shift1, gt, bound_th=0) == pytest.approx((0.5, 0.5, 0.5))
    # tolerance 1 px (cross-shaped disk): every ring pixel has a 4-neighbour on the other ring
    assert boundary_prf(shift1, gt, bound_th=1) == pytest.approx((1.0, 1.0, 1.0))
    # shift 2, tolerance 1: 5 of 8 matched each way -> F = 5/8
    assert boundary_prf(shift2, gt, bound_th=1) == pytest.approx((0.625, 0.625, 0.625))
    # diagonal shift, tolerance 1: the disk is a cross, so only the far corner of each ring
    # (reachable diagonally only) is unmatched -> 7/8 each way
    diag = square(6, 6, 2, 4, 2, 4)
    assert boundary_prf(diag, gt, bound_th=1) == pytest.approx((0.875, 0.875, 0.875))
    # default 0.008 x diagonal (8.49 px) rounds up to 1 px on a 6x6 image
    assert boundary_tolerance_px((6, 6)) == 1
    assert boundary_f(shift2, gt) == pytest.approx(0.625)
    assert boundary_tolerance_px((480, 854)) == 8  # DAVIS 480p
    assert boundary_prf(np.zeros((6, 6)), gt) == (0.0, 1.0, 0.0)
    assert boundary_prf(gt, np.zeros((6, 6))) == (0.0, 0.0, 1.0)
    assert boundary_f(np.zeros((6, 6)), np.zeros((6, 6))) == 1.0


# --------------------------------------------------------------------------- PSNR
def test_psnr_known_mse_and_masks():
    a = np.zeros((4, 5, 3))
    b = np.full((4, 5, 3), 0.1)  # MSE 0.01 -> 20 dB
    assert psnr(a, b) == pytest.approx(20.0, abs=1e-12)
    assert psnr(a, a) == math.inf
    c = b.copy()
    c[:2] = 0.0  # top half exact, bottom half MSE 0.01
    m = np.zeros((4, 5), bool)
    m[2:] = True
    assert psnr(a, c, m) == pytest.approx(20.0, abs=1e-12)
    assert psnr(a, c, ~m) == math.inf
    assert psnr(a, c) == pytest.approx(10 * math.log10(1 / 0.005), abs=1e-12)
    assert psnr(a, c, np.zeros((4, 5), bool)) is None
    assert psnr(a[:, :, 0], b[:, :, 0]) == pytest.approx(20.0)  # grey images
    with pytest.raises(DshgsError):
        psnr(a, b, np.ones((5, 4), bool))


# --------------------------------------------------------------------------- SSIM
def test_ssim_identical_is_one_and_constants_by_hand():
    rng = np.random.default_rng(0)
    a = rng.random((14, 17, 3))
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    # constant images: variances and covariance vanish, SSIM = (2xy + C1) / (x^2 + y^2 + C1)
    x, y = 0.5, 0.25
    expected = (2 * x * y + 1e-4) / (x * x + y * y + 1e-4)
    assert ssim(np.full((12, 12), x), np.full((12, 12), y)) == pytest.approx(expected, abs=1e-12)
    with pytest.raises(DshgsError):
        ssim(np.zeros((10, 20)), np.zeros((10, 20)))


def test_ssim_matches_direct_window_float64():
    rng = np.random.default_rng(1)
    a = rng.random((16, 19, 3))
    b = np.clip(a + 0.2 * rng.normal(size=a.shape), 0, 1)
    assert ssim_map(a, b).shape == (6, 9)
    ref = ssim_direct(a, b)
    assert 0.2 < ref < 0.95  # a real, non-trivial value
    assert ssim(a, b) == pytest.approx(ref, abs=1e-10)
    mask = np.zeros((16, 19), bool)
    mask[3:12, 8:19] = True
    assert ssim(a, b, mask) == pytest.approx(ssim_direct(a, b, mask), abs=1e-10)
    assert ssim(a, b, mask) != pytest.approx(ref, abs=1e-3)
    edge_only = np.zeros((16, 19), bool)
    edge_only[:5] = True  # no window fits there
    assert ssim(a, b, edge_only) is None
    # float32 input gives the same figure (computed in float64 inside)
    assert ssim(a.astype(np.float32), b.astype(np.float32)) == pytest.approx(ref, abs=1e-6)


# --------------------------------------------------------------------------- pose
def test_umeyama_recovers_known_sim3():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(10, 3))
    r = random_rotation(rng)
    s, t = 2.3, np.array([0.4, -1.0, 5.0])
    dst = s * src @ r.T + t
    s2, r2, t2 = umeyama_sim3(src, dst)
    assert s2 == pytest.approx(s, abs=1e-12)
    np.testing.assert_allclose(r2, r, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)
    assert np.linalg.det(r2) == pytest.approx(1.0)
    with pytest.raises(DshgsError):
        umeyama_sim3(src[:2], dst[:2])
    with pytest.raises(DshgsError):
        umeyama_sim3(np.ones((5, 3)), dst[:5])


def test_pose_errors_zero_under_pure_sim3():
    rng = np.random.default_rng(3)
    gt = trajectory(rng)
    est = apply_sim3(gt, 0.37, random_rotation(rng), np.array([1.0, 2.0, -3.0]))
    pe = pose_errors(est, gt)
    assert pe["rot_align"] == "sim3"
    assert pe["registered"] == 8 and pe["frames"] == 8
    assert pe["rot_err_deg"] < 1e-6
    assert pe["ate"] < 1e-10 and pe["ate_rel"] < 1e-10
    assert pe["sim3_scale"] == pytest.approx(1 / 0.37)


def test_pose_errors_two_degree_rotation_and_unregistered():
    rng = np.random.default_rng(4)
    gt = trajectory(rng)
    q, u = random_rotation(rng), np.array([0.5, 0.0, 1.0])
    est = apply_sim3(gt, 2.0, q, u)
    for p in est:  # rotate each camera about its own random axis by 2 degrees, centre kept
        c = -p[:3, :3].T @ p[:3, 3]
        p[:3, :3] = rot(rng.normal(size=3), 2.0) @ p[:3, :3]
        p[:3, 3] = -p[:3, :3] @ c
    est[3] = None
    est[6] = None
    pe = pose_errors(est, gt)
    assert pe["registered"] == 6 and pe["frames"] == 8
    assert pe["rot_err_deg"] == pytest.approx(2.0, abs=1e-9)
    assert pe["rot_err_deg_max"] == pytest.approx(2.0, abs=1e-9)
    assert pe["ate"] < 1e-10
    assert pe["per_frame_rot_err_deg"][3] is None and pe["per_frame_rot_err_deg"][0] == pytest.approx(2.0)
    # aligning by orientations absorbs part of the random per-camera offsets, never adds
    assert 0.5 < pe["rot_err_deg_orient"] <= 2.0 + 1e-9


def test_pose_errors_centre_noise_does_not_pose_as_rotation_error():
    # A nearly straight track (3% lateral bow) with exact rotations and noisy centres: the
    # Sim3 rotation about the track is tilted by the noise, so the orientations align instead.
    rng = np.random.default_rng(8)
    xs = np.linspace(0, 6, 12)
    gt = [w2c(random_rotation(rng), (x, 0.03 * x * (6 - x), 0.0)) for x in xs]
    est = apply_sim3(gt, 0.3, random_rotation(rng), np.array([1.0, 2.0, 3.0]))
    for p in est:
        p[:3, 3] += rng.normal(scale=0.002, size=3)  # centre noise only
    pe = pose_errors(est, gt)
    assert pe["rot_align"] == "orientation" and pe["rot_err_deg"] < 1e-9
    assert pe["rot_err_deg_sim3"] > 0.3 and pe["sim3_rot_sigma_deg"] > 0.3
    assert 0 < pe["ate_rel"] < 0.01


def test_pose_errors_ate_by_hand():
    # GT centres: square corners in z=0; estimate lifts them by +-h in the xy-sign pattern,
    # which is uncorrelated with the positions, so the best Sim3 is R = I, t = 0 and
    # s = 2 / (2 + h^2); residual per camera (s - 1) c + s d.
    h = 0.1
    corners = [(1, 1), (1, -1), (-1, 1), (-1, -1)]
    r = rot([1, 2, 3], 40.0)
    gt = [w2c(r, (x, y, 0.0)) for x, y in corners]
    est = [w2c(r, (x, y, h * x * y)) for x, y in corners]
    pe = pose_errors(est, gt)
    s = 2 / (2 + h * h)
    ate = math.sqrt(2 * (s - 1) ** 2 + s * s * h * h)
    assert pe["ate"] == pytest.approx(ate, abs=1e-12)
    assert pe["ate_rel"] == pytest.approx(ate / (4 + 2 * math.sqrt(2)), abs=1e-12)
    assert pe["rot_err_deg"] < 1e-6


def test_pose_errors_degenerate_cases_give_nulls():
    rng = np.random.default_rng(5)
    gt = trajectory(rng, 5)
    est = [gt[0], None, gt[2], None, None]
    pe = pose_errors(est, gt)
    assert pe["registered"] == 2 and pe["frames"] == 5
    assert pe["rot_err_deg"] is None and pe["ate"] is None and pe["ate_rel"] is None
    assert "at least 3" in pe["reason"]
    # fixed camera (tripod): ATE has no scale to align -> null; rotations still comparable
    rs = [rot([0, 1, 0], d) for d in (0, 5, 10, 15)]
    gt = [w2c(r, (0, 0, 0)) for r in rs]
    est = [w2c(rot([0, 1, 0], 2.0) @ r, (0, 0, 0)) for r in rs]  # one global offset
    pe = pose_errors(est, gt)
    assert pe["ate"] is None and pe["ate_rel"] is None
    assert pe["rot_align"] == "orientation" and pe["rot_err_deg"] < 1e-6
    # straight-line trajectory: the Sim3 rotation about the line is free -> orientation
    gt = [w2c(random_rotation(rng), (k, 0, 0)) for k in range(5)]
    est = apply_sim3(gt, 3.0, random_rotation(rng), np.zeros(3))
    pe = pose_errors(est, gt)
    assert pe["rot_align"] == "orientation"
    assert pe["rot_err_deg"] < 1e-6 and pe["ate"] < 1e-10
    assert pe["ate_rel"] < 1e-10
    # estimated centres all in one place while the GT moves: no Sim3, no ATE
    gt = trajectory(rng, 5)
    est = [w2c(p[:3, :3], (1.0, 1.0, 1.0)) for p in gt]
    pe = pose_errors(est, gt)
    assert pe["ate"] is None and "degenerate" in pe["reason"]
    assert pe["rot_align"] == "orientation" and pe["rot_err_deg"] < 1e-6
    with pytest.raises(DshgsError):
        pose_errors([np.eye(4)], [np.eye(4), np.eye(4)])


# --------------------------------------------------------------------------- evaluate()
H, W, N = 12, 16, 4


def write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[:, :, ::-1]  # RGB -> BGR
    elif img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, [2, 1, 0, 3]]
    assert cv2.imwrite(str(path), img)


def cameras_json(poses) -> dict:
    return {"width": W, "height": H, "fps": 10, "K": [[20, 0, W / 2], [0, 20, H / 2], [0, 0, 1]],
            "frames": [{"file": f"frames/{i:05d}.png", "world_to_camera": None if p is None else p.tolist()}
                       for i, p in enumerate(poses)]}


@pytest.fixture
def scene(tmp_path):
    """A 4-frame GT scene and an export with known errors."""
    rng = np.random.default_rng(6)
    gt, ex = tmp_path / "gt", tmp_path / "export"
    gt_mask = square(H, W, 4, 8, 4, 8)  # 16 pixels
    frames = rng.integers(20, 230, size=(N, H, W, 3), dtype=np.uint8)
    bg = np.full((H, W, 3), 100, np.uint8)
    poses = trajectory(rng, N)
    for i in range(N):
        write_png(gt / "frames" / f"{i:05d}.png", frames[i])
        write_png(gt / "masks" / f"{i:05d}.png", gt_mask.astype(np.uint8) * 255)
        write_png(gt / "background" / f"{i:05d}.png", bg)
        pm = square(H, W, 4, 8, 6, 10) if i == 1 else gt_mask  # frame 1: J = 8 / 24
        write_png(ex / "masks" / f"{i:05d}.png", pm.astype(np.uint8) * 255)
        pbg = bg + np.where(gt_mask[:, :, None], 40, 10).astype(np.uint8)  # +10 static, +40 dynamic
        write_png(ex / "background" / f"{i:05d}.png", pbg)
        write_png(ex / "render" / f"{i:05d}.png", frames[i] + np.uint8(5))
    (gt / "cameras.json").write_text(json.dumps(cameras_json(poses)))
    est = apply_sim3(poses, 0.5, random_rotation(rng), np.array([1.0, 0.0, 0.0]))
    est[2] = None
    (ex / "cameras.json").write_text(json.dumps(cameras_json(est)))
    (ex / "summary.json").write_text(json.dumps(
        {"stages": {"05_static": {"counts": {"static_gaussians": 1234}},
                    "06_dynamic": {"counts": {"dynamic_gaussians": 56, "dynamic_objects": 2}}}}))
    return gt, ex, frames, gt_mask


def test_evaluate_tiny_scene_expected_numbers(scene, tmp_path):
    gt, ex, frames, gt_mask = scene
    r = evaluate(ex, gt)
    assert r["masks"]["J"] == pytest.approx((3 + 1 / 3) / 4, abs=1e-12)
    assert r["masks"]["frames"] == 4
    # pixels: 3 x 16 right, frame 1 8 right, 8 static called dynamic, 8 missed
    assert r["masks"]["precision"] == pytest.approx(56 / 64) and r["masks"]["recall"] == pytest.approx(56 / 64)
    assert r["per_frame"]["mask_fp"] == [0, 8, 0, 0]
    f1 = boundary_f(square(H, W, 4, 8, 6, 10), gt_mask)  # tolerance ceil(0.008 * 20) = 1 px
    assert f1 < 1.0
    assert r["masks"]["F"] == pytest.approx((3 + f1) / 4, abs=1e-12)
    # background: error 10/255 on 176 static pixels, 40/255 on 16 dynamic ones
    mse_all = (176 * 10**2 + 16 * 40**2) / 192 / 255**2
    assert r["background"]["psnr"] == pytest.approx(10 * math.log10(1 / mse_all), abs=1e-9)
    assert r["background"]["psnr_static"] == pytest.approx(20 * math.log10(25.5), abs=1e-9)
    assert r["background"]["frames"] == 4
    bg = np.full((H, W, 3), 100 / 255)
    pbg = np.repeat((100 + np.where(gt_mask, 40, 10))[:, :, None], 3, axis=2) / 255
    assert r["background"]["ssim"] == pytest.approx(ssim(pbg, bg), abs=1e-12)
    assert r["background"]["ssim_static"] == pytest.approx(ssim(pbg, bg, ~gt_mask), abs=1e-12)
    assert r["background"]["ssim"] < r["background"]["ssim_static"] < 1
    # render = frame + 5/255 everywhere -> 20 log10(51)
    assert r["render"]["psnr"] == pytest.approx(20 * math.log10(51), abs=1e-9)
    exp_ssim = np.mean([ssim((frames[i] + 5) / 255.0, frames[i] / 255.0) for i in range(N)])
    assert r["render"]["ssim"] == pytest.approx(exp_ssim, abs=1e-12)
    # pose: a pure Sim3 with frame 2 unregistered
    assert r["pose"]["registered"] == 3 and r["pose"]["frames"] == 4
    assert r["pose"]["rot_err_deg"] < 1e-6 and r["pose"]["ate"] < 1e-9
    assert r["per_frame"]["rot_err_deg"][2] is None
    assert r["counts"] == {"dynamic_objects": 2, "static_gaussians": 1234, "dynamic_gaussians": 56}
    # absent prediction -> null, not zero
    assert r["foreground"]["J"] is None and r["foreground"]["frames"] == 0
    assert r["per_frame"]["J"][1] == pytest.approx(1 / 3)
    assert r["per_frame"]["frame"] == ["00000", "00001", "00002", "00003"]
    table = format_table(r)
    assert "0.8333" in table and "n/a" in table
    path = write_json(tmp_path / "out" / "eval.json", r)
    back = json.loads(path.read_text())
    assert back["masks"]["J"] == pytest.approx(2.5 / 3) and back["foreground"]["J"] is None


def test_evaluate_davis_like_gt_and_resized_prediction(scene, tmp_path):
    _, ex, _, gt_mask = scene
    davis = tmp_path / "davis"
    rng = np.random.default_rng(7)
    for i in range(N):
        write_png(davis / "masks" / f"{i:05d}.png", gt_mask.astype(np.uint8) * 255)
        write_png(davis / "frames" / f"{i:05d}.jpg", rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    big = tmp_path / "big"  # the export at twice the size: masks resized back by nearest
    for i in range(N):
        m = cv2.imread(str(ex / "masks" / f"{i:05d}.png"), cv2.IMREAD_GRAYSCALE)
        write_png(big / "masks" / f"{i:05d}.png", np.repeat(np.repeat(m, 2, 0), 2, 1))
    r = evaluate(big, davis)
    assert r["masks"]["J"] == pytest.approx(2.5 / 3, abs=1e-12)
    assert any("resized" in s and "nearest" in s for s in r["notes"])
    for sect, keys in (("background", ("psnr", "ssim", "psnr_static", "ssim_static")),
                       ("render", ("psnr", "ssim")), ("pose", ("rot_err_deg", "ate", "ate_rel"))):
        for k in keys:
            assert r[sect][k] is None, (sect, k)
    assert r["counts"] == {"dynamic_objects": None, "static_gaussians": None, "dynamic_gaussians": None}
    assert any("cameras" in s for s in r["notes"]) and any("summary.json" in s for s in r["notes"])
    # DAVIS has no clean background, but static pixels of the input are background
    r2 = evaluate(ex, davis)
    assert r2["background"]["psnr"] is None and r2["background"]["psnr_static_input"] is not None


def test_evaluate_foreground_alpha_and_frame_mismatch(scene):
    gt, ex, _, gt_mask = scene
    for i in range(N - 1):  # one frame short
        rgba = np.zeros((H, W, 4), np.uint8)
        rgba[..., 3] = gt_mask.astype(np.uint8) * 255 if i != 0 else 0
        write_png(ex / "foreground" / f"{i:05d}.png", rgba)
    r = evaluate(ex, gt)
    assert r["foreground"]["frames"] == 3
    assert r["foreground"]["J"] == pytest.approx(2 / 3, abs=1e-12)  # frame 0 empty alpha: J = 0
    assert any("foreground/ has 3 frames" in s for s in r["notes"])


def test_evaluate_errors_name_the_folder(tmp_path):
    with pytest.raises(DshgsError, match="nowhere"):
        evaluate(tmp_path, tmp_path / "nowhere")
    (tmp_path / "empty" / "frames").mkdir(parents=True)
    with pytest.raises(DshgsError, match="empty"):
        evaluate(tmp_path, tmp_path / "empty")


def test_evaluate_splits_the_render_error_by_gt_and_predicted_masks(scene, tmp_path):
    """The render's error per region (GT dynamic x export's masks), by hand: errors of 30, 60,
    20 and 5 levels on the hit, missed, extra and static pixels of the scene's masks."""
    gt, ex, frames, gt_mask = scene
    err = {"hit": 30, "missed": 60, "extra": 20, "static": 5}
    for i in range(N):
        pm = square(H, W, 4, 8, 6, 10) if i == 1 else gt_mask
        d = np.select([pm & gt_mask, ~pm & gt_mask, pm & ~gt_mask], [err["hit"], err["missed"], err["extra"]],
                      err["static"])[:, :, None]
        f = frames[i].astype(int)
        write_png(ex / "render" / f"{i:05d}.png", np.where(f < 128, f + d, f - d).astype(np.uint8))
    px = {"hit": 3 * 16 + 8, "missed": 8, "extra": 8, "static": N * H * W - 72}
    sq = {k: px[k] * err[k] ** 2 for k in err}
    reg = evaluate(ex, gt)["render"]["regions"]
    for k in err:
        assert reg[k]["pixels"] == pytest.approx(px[k] / (N * H * W), abs=1e-12)
        assert reg[k]["psnr"] == pytest.approx(20 * math.log10(255 / err[k]), abs=1e-9)
        assert reg[k]["error_share"] == pytest.approx(sq[k] / sum(sq.values()), abs=1e-12)
    assert sum(g["error_share"] for g in reg.values()) == pytest.approx(1.0, abs=1e-12)
    table = format_table(evaluate(ex, gt))
    assert "render PSNR missed" in table and "GT dynamic, not masked" in table


def test_evaluate_render_regions_are_null_without_gt_masks(scene, tmp_path):
    gt, ex, _, _ = scene
    for p in (gt / "masks").iterdir():
        p.unlink()
    assert evaluate(ex, gt)["render"]["regions"] is None


def test_evaluate_identical_render_is_inf_and_json_stays_strict(scene, tmp_path):
    gt, ex, frames, _ = scene
    for i in range(N):
        write_png(ex / "render" / f"{i:05d}.png", frames[i])
    r = evaluate(ex, gt)
    assert r["render"]["psnr"] == math.inf and r["render"]["ssim"] == pytest.approx(1.0, abs=1e-12)
    back = json.loads((write_json(tmp_path / "e.json", r)).read_text(), parse_constant=pytest.fail)
    assert back["render"]["psnr"] == "inf"
    assert "inf dB" in format_table(r)


def test_evaluate_gt_mask_of_wrong_size_is_named(scene):
    gt, ex, _, _ = scene
    bad = gt / "masks" / "00002.png"
    write_png(bad, np.zeros((H + 1, W), np.uint8))
    with pytest.raises(DshgsError, match="00002.png"):
        evaluate(ex, gt)


def _tiny_onnx(path: Path, spatial) -> Path:
    """A stand-in 'LPIPS' model: mean over N,C,H,W of (in0 - in1) * [1, 0, 0] per channel."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    shape = [1, 3, *spatial]
    w = numpy_helper.from_array(np.array([1, 0, 0], np.float32).reshape(1, 3, 1, 1), "w")
    graph = helper.make_graph(
        [helper.make_node("Sub", ["in0", "in1"], ["d"]), helper.make_node("Mul", ["d", "w"], ["dw"]),
         helper.make_node("ReduceMean", ["dw"], ["out"], keepdims=0)],
        "tiny", [helper.make_tensor_value_info("in0", TensorProto.FLOAT, shape),
                 helper.make_tensor_value_info("in1", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, [])], initializer=[w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def test_lpips_onnx_plumbing(scene, tmp_path):
    from dshgs.eval.lpips import LpipsOnnx

    a = np.zeros((H, W, 3))
    b = np.zeros((H, W, 3))
    b[:, :, 0] = 0.25  # red only: [-1,1] scaling gives a difference of -0.5 in channel 0 of 3
    dyn = LpipsOnnx(_tiny_onnx(tmp_path / "dyn.onnx", ["H", "W"]))
    assert dyn(a, b) == pytest.approx(-0.5 / 3, abs=1e-7)
    assert dyn(a[:, :, ::-1], b[:, :, ::-1]) == pytest.approx(0.0, abs=1e-7)  # channel order matters
    fixed = LpipsOnnx(_tiny_onnx(tmp_path / "fixed.onnx", [8, 8]))  # images resized to 8x8
    assert fixed(a, b) == pytest.approx(-0.5 / 3, abs=1e-7)
    gt, ex, _, _ = scene
    assert evaluate(ex, gt)["render"]["lpips"] is None
    r = evaluate(ex, gt, lpips_onnx=tmp_path / "dyn.onnx")
    assert r["render"]["lpips"] == pytest.approx(2 * 5 / 255 / 3, abs=1e-6)  # in0 = render = frame + 5/255
    with pytest.raises(DshgsError, match="missing.onnx"):
        LpipsOnnx(tmp_path / "missing.onnx")
