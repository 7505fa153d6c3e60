"""Stage 03 without intrinsics: focal self-calibration, the resolution-scaled threshold and
the certainty filter, on matches generated from known cameras."""
import numpy as np
import pytest

from dshgs.motion.twoview import classify_sequence
from dshgs.motion.twoview.classify import scaled_threshold
from dshgs.motion.twoview.focal import self_calibrate
from dshgs.params import configure
from dshgs.motion.twoview.config import ClassifyConfig

W, H = 256, 144


def _pair(f, rng, motion="translate", n=1500, noise=0.1):
    """Matches of random static points (depth 3..12) between two cameras of focal f."""
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    a = np.c_[rng.uniform(0, W, n), rng.uniform(0, H, n)]
    z = rng.uniform(3.0, 12.0, n)
    X = np.c_[(a - K[:2, 2]) / f * z[:, None], z]
    ang = np.radians(rng.uniform(1.0, 3.0))
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    t = np.array([rng.uniform(0.3, 0.6), rng.uniform(-0.1, 0.1), rng.uniform(0.1, 0.4)]) \
        if motion == "translate" else np.zeros(3)
    Xb = X @ R.T + t
    b = Xb[:, :2] / Xb[:, 2:3] * f + K[:2, 2] + rng.normal(0, noise, a.shape)
    return a, b


@pytest.mark.parametrize("f", [150.0, 222.0, 400.0])
def test_self_calibration_finds_the_focal(f):
    rng = np.random.default_rng(int(f))
    pairs = [_pair(f, rng) for _ in range(6)]
    est = self_calibrate(pairs, W, H, threshold_px=0.45)
    assert est.focal is not None and abs(est.focal / f - 1) < 0.08, (est.focal, est.reason)
    assert est.pairs == 6 and len(est.grid) == len(est.cost)


def test_self_calibration_says_nothing_under_pure_rotation():
    """A rotating camera has no parallax: E fits every focal equally badly (or well)."""
    rng = np.random.default_rng(1)
    est = self_calibrate([_pair(222.0, rng, motion="rotate") for _ in range(6)], W, H, 0.45)
    assert est.focal is None and est.reason


def test_scaled_threshold():
    assert scaled_threshold(1.5, 854, 0.3, 854, 480) == 1.5
    assert scaled_threshold(1.5, 854, 0.3, 1708, 960) == 3.0
    assert abs(scaled_threshold(1.5, 854, 0.3, 256, 144) - 1.5 * 256 / 854) < 1e-12
    assert scaled_threshold(1.5, 854, 0.3, 128, 72) == 0.3   # never under the noise floor
    assert scaled_threshold(1.5, 0, 0.3, 128, 72) == 1.5     # side 0: no scaling


def _scene(f=222.0, T=5, seed=0, wrong_uncertain=0):
    """T frames, one static instance (1, left half) and one mover (2, right half) whose
    matches jump 4 px across the epipolar lines; `wrong_uncertain` static matches per pair
    are off by 5 px but carry certainty 0.1 (what the FB check gives a matching failure)."""
    rng = np.random.default_rng(seed)
    ids = np.zeros((H, W), np.uint32)
    ids[:, : W // 2] = 1
    ids[40:100, 160:230] = 2
    pairs = []
    for i in range(T - 1):
        a, b = _pair(f, rng)
        cert = np.ones(len(a), np.float32)
        on_mover = (a[:, 0] >= 160) & (a[:, 0] < 230) & (a[:, 1] >= 40) & (a[:, 1] < 100)
        b[on_mover] += [0.0, 4.0]
        if wrong_uncertain:
            bad = np.flatnonzero((a[:, 0] < W // 2))[:wrong_uncertain]
            b[bad] += [5.0, -5.0]
            cert[bad] = 0.1
        pairs.append({"i": i, "j": i + 1, "ptsA": a, "ptsB": b, "certainty": cert})
    return [ids] * T, pairs


def test_unknown_K_self_calibrates_and_classifies():
    ids, pairs = _scene()
    res = classify_sequence(ids, pairs, None, K_known=False, frame_size=(W, H),
                            cfg=configure(ClassifyConfig, **{"bias": "none", "candidates": "instances",
                                                             "refine": "none", "aperture_frac": 0.0}))
    assert res.focal is not None and abs(res.focal["focal"] / 222.0 - 1) < 0.08
    assert "self-calibrated focal" in res.notes[0]
    assert res.dynamic == {2}


def test_uncertain_matches_are_not_evidence_of_motion():
    """Half of the static instance's matches are wrong but uncertain: with min_certainty
    they are dropped and the instance stays static; without, it is called dynamic."""
    ids, pairs = _scene(wrong_uncertain=420)
    kw = dict(K_known=True, frame_size=(W, H))
    K = np.array([[222.0, 0, W / 2], [0, 222.0, H / 2], [0, 0, 1]])
    base = {"bias": "none", "candidates": "instances", "refine": "none", "aperture_frac": 0.0}
    assert classify_sequence(ids, pairs, K, cfg=configure(ClassifyConfig, **base), **kw).dynamic == {2}
    assert classify_sequence(ids, pairs, K, cfg=configure(ClassifyConfig, **{**base, "min_certainty": 0.0}),
                             **kw).dynamic == {1, 2}
