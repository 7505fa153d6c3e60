"""dshgs.match: pairs, sampling, coordinate conventions and accuracy of the classical
backends on image pairs whose true correspondence is known exactly (zooms, shifts)."""
import cv2
import numpy as np
import pytest

from dshgs.errors import DshgsError
from dshgs.match import (MatchResult, grid_centres, make_matcher, match, pair_filename,
                         pairs_for, read_pair, resolve_backend, sample_by_certainty,
                         write_pair)
from dshgs.match.base import resize_max_side
from dshgs.match.viz import draw_matches


def texture(h=240, w=320, seed=0, blur=1.0):
    """Band-limited random colour texture, uint8 [h,w,3] (corners and blobs everywhere)."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(0, 1, (h // 4, w // 4, 3)).astype(np.float32)
    img = cv2.GaussianBlur(cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC), (0, 0), blur)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def zoom_about_corner(img, s):
    """B = A scaled by s about the image's top-left CORNER, cropped to A's size.

    cv2.resize maps continuous coordinates with the corner as origin (dst x+0.5 =
    s (src x+0.5)), so in the COLMAP convention the true match of a is exactly s * a."""
    h, w = img.shape[:2]
    big = cv2.resize(img, (int(round(w * s)), int(round(h * s))), interpolation=cv2.INTER_LINEAR)
    return big[:h, :w]


def shift(img, dx, dy):
    """B(x) = A(x - d) for integer d: the true match of a is a + d."""
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_REFLECT)


# --------------------------------------------------------------------------- pairs


def test_pairs_for():
    assert pairs_for(10, 5, 1) == [(0, 5), (1, 6), (2, 7), (3, 8), (4, 9)]
    assert pairs_for(10, 5, 2) == [(0, 5), (2, 7), (4, 9)]
    assert pairs_for(10, 3, 4) == [(0, 3), (4, 7)]
    assert pairs_for(5, 5, 1) == []
    assert pairs_for(2, 1, 1) == [(0, 1)]
    with pytest.raises(DshgsError, match="delta"):
        pairs_for(10, 0, 1)
    assert pair_filename(3, 8) == "00003_00008.npz"


def test_pair_npz_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 100, (50, 2)), rng.uniform(0, 100, (50, 2))
    dense = MatchResult(a, b, rng.uniform(size=50), warp=rng.uniform(size=(6, 8, 2)),
                        warp_certainty=rng.uniform(size=(6, 8)))
    write_pair(tmp_path / "p.npz", dense, 3, 8)
    back, i, j = read_pair(tmp_path / "p.npz")
    assert (i, j) == (3, 8)
    np.testing.assert_array_equal(back.ptsA, a.astype(np.float32))
    np.testing.assert_array_equal(back.warp, dense.warp)
    assert back.ptsA.dtype == np.float32 and back.warp.shape == (6, 8, 2)
    write_pair(tmp_path / "s.npz", MatchResult(a, b, np.ones(50)), 0, 1)
    z = np.load(tmp_path / "s.npz")
    assert set(z.files) == {"ptsA", "ptsB", "certainty", "i", "j"}
    np.savez(tmp_path / "bad.npz", ptsA=a)
    with pytest.raises(DshgsError, match="lacks"):
        read_pair(tmp_path / "bad.npz")
    with pytest.raises(DshgsError, match="equal length"):
        MatchResult(a, b[:10], np.ones(50))


# --------------------------------------------------------------------------- sampling


def test_sample_by_certainty_follows_roma_threshold_rule():
    rng = np.random.default_rng(0)
    cert = np.zeros((400, 500))
    cert[:100] = 1.0       # 50k confident
    cert[100:200] = 0.3    # 50k above the threshold: drawn like the confident ones
    cert[200:300] = 0.02   # 50k unsure: weight 0.02
    # rows 300..399 are 0: never drawn
    idx = sample_by_certainty(cert, 2000, rng, threshold=0.05)
    assert len(idx) == 2000 and len(np.unique(idx)) == 2000 and np.all(np.diff(idx) > 0)
    rows = idx // 500
    n1, n03, n002 = (rows < 100).sum(), ((rows >= 100) & (rows < 200)).sum(), \
        ((rows >= 200) & (rows < 300)).sum()
    assert (rows < 300).all()
    # expected 990 : 990 : 20 (weights 1 : 1 : 0.02), binomial spread ~ +-31 and +-4.4
    assert abs(n1 - n03) < 150
    assert 5 <= n002 <= 40
    # fewer candidates than asked: all of them, nothing else
    few = np.zeros(100)
    few[[3, 50, 70]] = [0.5, 1.0, 0.01]
    np.testing.assert_array_equal(sample_by_certainty(few, 10, rng), [3, 50, 70])
    # deterministic for a seed
    np.testing.assert_array_equal(sample_by_certainty(cert, 500, np.random.default_rng(7)),
                                  sample_by_certainty(cert, 500, np.random.default_rng(7)))


def test_grid_centres_and_resize_scale():
    g = grid_centres(2, 4, 10, 20)  # 2x4 cells over a 20x10 image: cells 5 px wide, 5 high
    np.testing.assert_allclose(g[0, :, 0], [2.5, 7.5, 12.5, 17.5])
    np.testing.assert_allclose(g[:, 0, 1], [2.5, 7.5])
    small, (sx, sy) = resize_max_side(np.zeros((300, 500, 3), np.uint8), 250)
    assert small.shape == (150, 250, 3) and (sx, sy) == (0.5, 0.5)
    same, s = resize_max_side(np.zeros((30, 50, 3), np.uint8), 640)
    assert same.shape == (30, 50, 3) and s == (1.0, 1.0)


# --------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("max_side", [0, 160])
def test_sift_zoom_by_two_recovers_exact_scale_about_the_corner(max_side):
    """A half-pixel convention slip would show as a 0.5 px (x s) offset here."""
    A = texture(seed=1)
    B = zoom_about_corner(A, 2.0)
    res = make_matcher("sift", max_side=max_side).match(A, B)
    assert len(res) >= 40
    err = res.ptsB - 2.0 * res.ptsA
    good = np.linalg.norm(err, axis=1) < 3
    assert good.mean() > 0.9
    assert np.abs(np.median(err[good], axis=0)).max() < 0.15 * (2 if max_side else 1)
    assert ((res.certainty > 0.2 - 1e-6) & (res.certainty <= 1)).all()  # 1 - d1/d2, ratio 0.8


def test_sift_ratio_and_cap():
    A, B = texture(seed=2), shift(texture(seed=2), 7, -4)
    base = make_matcher("sift")
    fa, fb = base.features(A), base.features(B)  # the tests only change the matching
    loose = make_matcher("sift", ratio=1.0, num_matches=0).match_features(fa, fb)
    strict = make_matcher("sift", ratio=0.6, num_matches=0).match_features(fa, fb)
    capped = make_matcher("sift", ratio=1.0, num_matches=25).match_features(fa, fb)
    assert len(strict) < len(loose)
    assert len(capped) == 25 and capped.certainty.min() >= np.sort(loose.certainty)[-25] - 1e-6
    d = strict.ptsB - strict.ptsA - [7, -4]
    assert np.median(np.linalg.norm(d, axis=1)) < 0.1


def test_dense_identical_images_lattice_and_certainty():
    A = texture(seed=3)
    m = make_matcher("dense", max_side=160, num_matches=1000, warp_side=40)
    res = m.match(A, A)
    assert len(res) == 1000
    # matched at the centres of the 160x120 matching pixels: x = (c + 0.5) * 2 = 1, 3, 5 ...
    np.testing.assert_allclose(np.mod(res.ptsA, 2.0), 1.0, atol=1e-4)
    np.testing.assert_allclose(res.ptsB, res.ptsA, atol=0.05)
    assert res.certainty.min() > 0.9
    assert res.warp.shape == (30, 40, 2) and res.warp_certainty.shape == (30, 40)
    np.testing.assert_allclose(res.warp, grid_centres(30, 40, 240, 320), atol=0.05)


@pytest.mark.parametrize("max_side", [0, 160])
def test_dense_zoom_matches_and_warp(max_side):
    A = texture(seed=4)
    s = 1.1
    B = zoom_about_corner(A, s)
    res = make_matcher("dense", max_side=max_side, num_matches=3000).match(A, B, seed=1)
    err = np.linalg.norm(res.ptsB - s * res.ptsA, axis=1)
    assert np.median(err) < (0.15 if max_side == 0 else 0.3)
    assert (err > 3).mean() < 0.1
    g = grid_centres(*res.warp.shape[:2], 240, 320)
    sure = res.warp_certainty > 0.5
    assert sure.mean() > 0.4
    assert np.median(np.linalg.norm(res.warp - s * g, axis=-1)[sure]) < 0.3
    # A's right and bottom margins leave image B (x s > 320): almost no certainty there
    # (a few cells where the flow latches onto something inside B and is consistent both
    # ways: the forward-backward check cannot see those)
    margin = 6 * 320 / (max_side or 320)  # 6 px at the matching resolution
    out = (s * g[..., 0] > 320 + margin) | (s * g[..., 1] > 240 + margin)
    assert np.percentile(res.warp_certainty[out], 95) < 0.1
    assert res.warp_certainty[out].mean() < 0.05
    leaving = (s * res.ptsA[:, 0] > 323) | (s * res.ptsA[:, 1] > 243)
    assert leaving.mean() < 0.02


def test_dense_shift_certainty_is_zero_where_the_match_leaves_image_b():
    A = texture(seed=5)
    B = shift(A, 12, 0)
    m = make_matcher("dense", max_side=0, num_matches=4000)
    res = m.match(A, B, seed=0)
    d = res.ptsB - res.ptsA - [12, 0]
    assert np.median(np.linalg.norm(d, axis=1)) < 0.1
    assert res.ptsA[:, 0].max() < 320 - 12 + 1  # nothing drawn from the leaving strip
    flow, cert = m.flow_and_certainty(cv2.cvtColor(A, cv2.COLOR_RGB2GRAY),
                                      cv2.cvtColor(B, cv2.COLOR_RGB2GRAY))
    assert cert[:, 320 - 10:].max() == 0.0
    assert np.median(cert[:, 20:300]) > 0.8
    # the same seed gives the same sample; another seed another one
    np.testing.assert_array_equal(m.match(A, B, seed=0).ptsA, res.ptsA)
    assert not np.array_equal(m.match(A, B, seed=1).ptsA, res.ptsA)


def test_dense_and_sift_on_images_of_different_sizes():
    A = texture(seed=6)
    B = cv2.resize(A, (240, 180), interpolation=cv2.INTER_AREA)  # same view, 0.75 scale
    for name in ("dense", "sift"):
        res = match(A, B, backend=name)
        err = np.linalg.norm(res.ptsB - 0.75 * res.ptsA, axis=1)
        assert np.median(err) < 0.3, name


# --------------------------------------------------------------------------- plumbing


def test_make_matcher_and_resolve_backend(tmp_path):
    with pytest.raises(DshgsError, match="unknown"):
        make_matcher("nope")
    with pytest.raises(DshgsError, match="no option"):
        make_matcher("sift", fb_sigma=1.0)
    assert resolve_backend("auto", "dense")[0] == "dense"
    assert resolve_backend("auto", "sparse")[0] == "sift"
    assert resolve_backend("classical", "sparse")[0] == "sift"
    with pytest.raises(DshgsError, match="roma_weights"):
        resolve_backend("roma", "dense")
    with pytest.raises(DshgsError, match="no such file"):
        resolve_backend("auto", "dense", str(tmp_path / "missing.pth"), str(tmp_path / "d.pth"))
    with pytest.raises(DshgsError, match="mode"):
        resolve_backend("auto", "fast")
    with pytest.raises(DshgsError, match="backend"):
        resolve_backend("gpu", "dense")


def test_draw_matches_shapes():
    A = texture(h=60, w=80)
    res = MatchResult([[10.5, 10.5], [70.0, 50.0]], [[12.0, 11.0], [60.0, 40.0]], [1.0, 0.1])
    pic = draw_matches(A, A, res)
    assert pic.dtype == np.uint8 and pic.shape == (2 * 480, 640, 3)  # enlarged 8x, stacked
    portrait = draw_matches(A.transpose(1, 0, 2), A.transpose(1, 0, 2), res, min_width=0)
    assert portrait.shape == (80, 120, 3)
    # the first match is drawn in green (certainty 1) at its COLMAP position x 8
    c = int(np.round(10.5 * 8 - 0.5))
    assert tuple(pic[c, c]) == (0, 255, 60)
    assert tuple(pic[c + 5, c + 5]) != (0, 255, 60)


# --------------------------------------------------------------------------- chained flow


def _shifting_video(frames=6, step=(7, 3), size=(160, 120)):
    """Frames cut from one texture, moving `step` px per frame: frame t matches frame s at
    x + (s - t) * step exactly (integer crops, no resampling)."""
    w, h = size
    big = texture(h + frames * abs(step[1]) + 20, w + frames * abs(step[0]) + 20, seed=3)
    out = []
    for t in range(frames):
        x0, y0 = 10 + frames * step[0] - t * step[0], 10 + frames * step[1] - t * step[1]
        out.append(np.ascontiguousarray(big[y0:y0 + h, x0:x0 + w]))
    return out


def test_chained_flow_is_exact_and_shares_its_steps():
    from dshgs.match.dense import DenseFlowMatcher

    video = _shifting_video()
    m = DenseFlowMatcher(num_matches=1500, chain=True)
    calls = []
    flow = m._flow
    m._flow = lambda a, b: calls.append(1) or flow(a, b)
    for i in range(len(video) - 3):  # pairs (0,3) (1,4) (2,5): steps 0..4, each both ways
        r = m.match_in_sequence(i, i + 3, lambda t: video[t], seed=i)
        err = np.linalg.norm(r.ptsB - r.ptsA - 3 * np.array([7.0, 3.0]), axis=1)
        sure = r.certainty > 0.5
        assert sure.mean() > 0.6 and np.median(err[sure]) < 0.1 and np.percentile(err[sure], 95) < 0.5
        # a chain leaving the image is never certain: points whose true match is outside B
        outside = (r.ptsA[:, 0] + 21 > 160) | (r.ptsA[:, 1] + 9 > 120)
        assert not (sure & outside).any()
    assert len(calls) == 2 * 5  # 5 consecutive steps x 2 directions, none recomputed
    direct = DenseFlowMatcher(num_matches=1500, chain=False)
    a = direct.match_in_sequence(0, 3, lambda t: video[t], seed=0)
    b = direct.match(video[0], video[3], seed=0)
    np.testing.assert_array_equal(a.ptsB, b.ptsB)  # chain=False is the plain pair match


def test_sliding_chain_composes_each_window_in_order_with_few_combines():
    """The two-stack queue gives exactly step(i) ... step(j - 1) in order (list concatenation:
    associative, not commutative) for every window of a stride-1 or stride-2 sweep, and a
    window moving back or jumping ahead; about three combines per pair whatever the length
    (Δt 40: under 4 per pair against 39 composed step by step)."""
    from dshgs.match.dense import SlidingChain

    n = [0]

    def cat(a, b):
        n[0] += 1
        return a + b

    for delta, stride in ((2, 1), (7, 1), (7, 2), (40, 1), (5, 9)):
        chain, n[0] = SlidingChain(lambda t: [t], cat), 0
        pairs = [(i, i + delta) for i in range(0, 200 - delta, stride)]
        for i, j in pairs:
            assert chain.window(i, j) == list(range(i, j))
        if stride == 1:
            assert n[0] < 4 * len(pairs), (delta, n[0])
    chain = SlidingChain(lambda t: [t], cat)
    assert chain.window(10, 15) == list(range(10, 15))
    assert chain.window(3, 8) == list(range(3, 8))       # back: afresh
    assert chain.window(50, 51) == [50]                  # past the window: afresh
    with pytest.raises(ValueError):
        chain.window(5, 5)


def test_chained_flow_by_the_queue_matches_composing_step_by_step():
    """On a smooth zoom-and-shift video the queue's grouping of the compositions gives the flow
    of composing step after step within interpolation error (median under 0.01 px)."""
    from dshgs.match.dense import DenseFlowMatcher

    big = cv2.GaussianBlur(texture(400, 520, seed=5), (0, 0), 1.5)
    frames = []
    for t in range(14):  # a slow zoom about an off-centre point plus a drift
        s = 1.0 + 0.01 * t
        A = np.float32([[s, 0, -s * 260 + 80 + 1.5 * t], [0, s, -s * 200 + 60 + 0.7 * t]])
        frames.append(cv2.warpAffine(big, A, (160, 120), flags=cv2.INTER_LINEAR))
    m = DenseFlowMatcher(chain=True)

    def gray(t):
        return cv2.cvtColor(frames[t], cv2.COLOR_RGB2GRAY)

    for i in range(0, 14 - 6):
        fq, lq = m._window(True, i, i + 6, gray)
        fs, ls = DenseFlowMatcher._compose([m._step(t, True, gray) for t in range(i, i + 6)])
        ok = ~(lq | ls)
        assert ok.mean() > 0.5 and (lq != ls).mean() < 0.02
        assert np.median(np.linalg.norm(fq - fs, axis=2)[ok]) < 0.01


def test_hop_chain_matches_composing_the_hop_flows():
    """With hop 2 the pair (i, i + 6) is the composition of the flows i -> i+2 -> i+4 -> i+6
    (each one DIS call over two frames), whatever i's parity; a pair that is not a whole number
    of hops is one direct call, as `match` gives."""
    from dshgs.match.dense import DenseFlowMatcher

    big = cv2.GaussianBlur(texture(400, 520, seed=5), (0, 0), 1.5)
    frames = []
    for t in range(14):
        s = 1.0 + 0.005 * t
        A = np.float32([[s, 0, -s * 260 + 80 + 0.8 * t], [0, s, -s * 200 + 60 + 0.4 * t]])
        frames.append(cv2.warpAffine(big, A, (160, 120), flags=cv2.INTER_LINEAR))

    def gray(t):
        return cv2.cvtColor(frames[t], cv2.COLOR_RGB2GRAY)

    m = DenseFlowMatcher(chain=True, hop=2)
    ref = DenseFlowMatcher(chain=False)
    for i in range(0, 14 - 6):
        fq, lq = m._window(True, i, i + 6, gray)
        fs, ls = DenseFlowMatcher._compose([ref._flow(gray(t), gray(t + 2)) for t in range(i, i + 6, 2)])
        ok = ~(lq | ls)
        assert ok.mean() > 0.5 and (lq != ls).mean() < 0.02
        assert np.median(np.linalg.norm(fq - fs, axis=2)[ok]) < 0.01, i
    a = DenseFlowMatcher(chain=True, hop=2).match_in_sequence(0, 5, lambda t: frames[t], seed=0)
    b = ref.match(frames[0], frames[5], seed=0)
    assert np.array_equal(a.ptsA, b.ptsA) and np.array_equal(a.ptsB, b.ptsB)
