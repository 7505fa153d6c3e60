"""Fine candidates (superpixels inside instances), the params check and JSON-safe scores."""
import json
import math

import numpy as np
import pytest

from dshgs.io import json_safe
from dshgs.motion.twoview.fine import fine_masks, window_ratio
from dshgs.params import check, defaults
from dshgs.errors import DshgsError
from dshgs.params import configure
from dshgs.motion.twoview.config import ClassifyConfig


def test_window_ratio_pools_counts_over_the_window_and_is_static_without_matches():
    n_all = np.array([[0, 10], [0, 0], [0, 4], [0, 6]], float)
    n_cons = np.array([[0, 10], [0, 0], [0, 0], [0, 3]], float)
    r = window_ratio(n_all, n_cons, 1)
    # instance 1, frame 1: frames 0..2 -> (10 + 0 + 0) / (10 + 0 + 4)
    assert r[1, 1] == pytest.approx(10 / 14)
    assert r[3, 1] == pytest.approx(3 / 10)          # frames 2..3 (clipped at the end)
    assert r[0, 1] == pytest.approx(10 / 10)         # frames 0..1
    assert np.all(r[:, 0] == 1.0)                    # never matched: static prior
    assert window_ratio(n_all, n_cons, 0)[1, 1] == 1.0


def _textured(h, w, seed):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 255, (h, w, 3)).astype(np.uint8)


def test_fine_masks_split_a_drifting_instance_by_its_own_matches():
    """One instance covers a mover (left half, every match inconsistent) and background
    (right half, every match consistent): the per-instance ratio is 0.5, the fine candidates
    get the left half only."""
    h, w = 40, 80
    ids = np.ones((h, w), np.uint32)
    ys, xs = np.mgrid[0:h, 0:w]
    pts = np.c_[xs.ravel() + 0.5, ys.ravel() + 0.5][::3]
    cons = pts[:, 0] >= 40
    img = np.zeros((h, w, 3), np.uint8)
    img[:, :40] = (200, 30, 30)   # a colour edge where the mover ends: superpixels follow it
    img[:, 40:] = (30, 30, 200)
    masks, dyn_area, area, _ = fine_masks([ids], [[(pts, cons)]], 2, lambda t: img, (1.0, 1.0),
                                       superpixel_px=10, window=0, shrink=2.0, tau_ratio=0.5)
    m = masks[0]
    assert m[:, :40].all() and not m[:, 40:].any()
    assert dyn_area[1] == 40 * h and area[1] == w * h


def test_union_keeps_a_straddling_instance_s_static_superpixels_static():
    """Instance 1 (the top half) straddles a colour edge: left of it a mover (matches 4 px
    across the epipolar lines), right of it static background with 5 % bad matches;
    instance 2 (the bottom half) is static. Instance 1's whole track is dynamic (ratio
    ~0.3), so union adds it; the superpixels right of the edge have many matches, ~95 %
    consistent, and union_static_ratio 0.85 keeps them static (1.01 = off: all of it)."""
    from dshgs.motion.twoview import classify_sequence

    h, w, f, edge = 60, 120, 100.0, 80
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    rng = np.random.default_rng(0)
    ids = np.full((h, w), 2, np.uint32)
    ids[: h // 2] = 1
    img = np.zeros((h, w, 3), np.uint8)
    img[:, :edge] = (200, 30, 30)
    img[:, edge:] = (30, 30, 200)
    pairs = []
    for i in range(2):
        n = 3000
        a = np.c_[rng.uniform(0, w, n), rng.uniform(0, h, n)]
        z = rng.uniform(3.0, 8.0, n)
        X = np.c_[(a - K[:2, 2]) / f * z[:, None], z] + [0.3, 0.0, 0.0]  # sideways camera
        b = X[:, :2] / X[:, 2:3] * f + K[:2, 2] + rng.normal(0, 0.05, a.shape)
        top = a[:, 1] < h // 2
        mover = top & (a[:, 0] < edge)
        bad = top & ~mover & (rng.uniform(size=n) < 0.05)
        b[mover | bad] += [0.0, 4.0]
        pairs.append({"i": i, "j": i + 1, "ptsA": a, "ptsB": b})
    base = {"bias": "none", "candidates": "union", "superpixel_px": 10, "propagate": False,
            "refine": "none"}
    kw = dict(K_known=True, frame_size=(w, h), image=lambda t: img)
    res = classify_sequence([ids] * 3, pairs, K, cfg=configure(ClassifyConfig, **base), **kw)
    assert res.pairs[0]["model"] == "essential" and res.dynamic == {1}
    for t in range(3):
        m = res.raw_mask(t)[: h // 2]
        # (the mover's points land up to 10 px right of the edge in frame 1: the camera moves)
        assert m[:, : edge - 6].mean() > 0.95 and m[:, edge + 12:].mean() < 0.05, t
        assert not res.raw_mask(t)[h // 2:].any()
    off = classify_sequence([ids] * 3, pairs, K, cfg=configure(ClassifyConfig, **{**base, "union_static_ratio": 1.01}),
                            **kw)
    assert all(off.raw_mask(t)[: h // 2].all() for t in range(3))


def test_fine_masks_shrink_towards_the_instance_ratio():
    """A candidate without matches takes its instance's windowed ratio."""
    h, w = 20, 20
    ids = np.zeros((h, w), np.uint32)
    ids[:, :10] = 1
    pts = np.array([[2.5, 2.5], [3.5, 5.5], [4.5, 15.5]])  # all in instance 1, top-left
    img = _textured(h, w, 0)
    kw = dict(superpixel_px=5, window=0, tau_ratio=0.5)
    dyn = fine_masks([ids], [[(pts, np.zeros(3, bool))]], 2, lambda t: img, (1.0, 1.0),
                     shrink=1.0, **kw)[0][0]
    assert dyn[:, :10].all() and not dyn[:, 10:].any()  # instance 1 ratio 0 -> all dynamic
    stat = fine_masks([ids], [[(pts, np.ones(3, bool))]], 2, lambda t: img, (1.0, 1.0),
                      shrink=1.0, **kw)[0][0]
    assert not stat.any()
    # an instance without replicated evidence (classify's min_evidence_pairs) stays static
    none = fine_masks([ids], [[(pts, np.zeros(3, bool))]], 2, lambda t: img, (1.0, 1.0),
                      shrink=1.0, evidenced=np.zeros(2, bool), **kw)[0][0]
    assert not none.any()


def test_check_params_rejects_out_of_range_thresholds():
    check(ClassifyConfig, defaults(ClassifyConfig), "03_classify")
    for bad in ({"tau_density": 0.0}, {"tau_ratio": 1.0}, {"tau_ratio": -0.1},
                {"tau_density": 1.5}, {"candidates": "pixels"}, {"criterion": "magic"},
                {"threshold_px": 0.0}, {"min_threshold_px": 2.0, "threshold_px": 1.0}):
        with pytest.raises(DshgsError, match="03_classify"):
            check(ClassifyConfig, bad, "03_classify")
    with pytest.raises(DshgsError, match="unknown param"):
        configure(ClassifyConfig, **{"tau": 0.5})


def test_json_safe_writes_null_for_undefined_numbers():
    s = json_safe({"ratio": float("nan"), "p": [math.inf, np.float32(0.25), np.int64(3)],
                   "ok": np.bool_(True)})
    assert json.loads(json.dumps(s, allow_nan=False)) == {"ratio": None, "p": [None, 0.25, 3],
                                                          "ok": True}


def test_stage_module_is_cheap_and_checks_params():
    import importlib.util
    import subprocess
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "stages/03_classify/stage.py"
    code = ("import importlib.util, sys; s = importlib.util.spec_from_file_location('s', "
            f"{str(path)!r}); m = importlib.util.module_from_spec(s); s.loader.exec_module(m); "
            "print(sorted(k for k in ('numpy', 'cv2', 'torch') if k in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    spec = importlib.util.spec_from_file_location("stage03", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    with pytest.raises(DshgsError, match="tau_ratio"):
        mod.check_params({**mod.PARAMS, "tau_ratio": 2.0})
