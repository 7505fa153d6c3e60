"""Eq. 1 on hand-made matches and masks: exact densities, ratios and verdicts."""
import dataclasses

import numpy as np
import pytest

from dshgs.motion.twoview import aggregate, decide, observe
from dshgs.motion.twoview.density import ids_at
from dshgs.params import configure
from dshgs.motion.twoview.config import ClassifyConfig


def _id_map():
    m = np.zeros((10, 10), np.uint32)
    m[0:5, 0:5] = 1  # area 25
    m[5:10, 5:10] = 2  # area 25
    return m


def _pts(rows_cols):
    # pixel centres in the COLMAP convention: (col + 0.5, row + 0.5)
    return np.array([[c + 0.5, r + 0.5] for r, c in rows_cols], np.float64)


def test_ids_at_uses_floor_of_colmap_coordinates_and_drops_outside():
    m = _id_map()
    pts = np.array([[4.99, 4.99], [5.0, 5.0], [0.0, 0.0], [-0.01, 3], [10.0, 9.5], [9.99, 9.99]])
    assert ids_at(pts, m).tolist() == [1, 2, 1, 0, 0, 2]
    # a half-resolution id map: frame pixel (x, y) -> mask pixel (x/2, y/2)
    half = m[::2, ::2]
    assert ids_at(np.array([[3.0, 3.0], [8.0, 8.0], [9.0, 1.0]]), half, (0.5, 0.5)).tolist() == [1, 2, 0]


def test_density_and_ratio_exact_over_two_pairs():
    m = _id_map()
    # pair (0,1): inst 1 has 5 matches (3 consistent), inst 2 has 4 (1 consistent), bg 2 (2)
    pA = _pts([(0, 0), (1, 1), (2, 2), (3, 3), (4, 4), (5, 5), (6, 6), (7, 7), (8, 8),
               (0, 9), (9, 0)])
    cA = np.array([1, 1, 1, 0, 0, 1, 0, 0, 0, 1, 1], bool)
    # pair (1,2): inst 1: 2 matches (2 consistent), inst 2: 2 (0 consistent)
    pB = _pts([(0, 1), (1, 0), (9, 9), (8, 9)])
    cB = np.array([1, 1, 0, 0], bool)
    obs = [observe(0, (0, 1), pA, cA, m, 3), observe(1, (1, 2), pB, cB, m, 3)]
    assert obs[0].frame_density == pytest.approx(6 / 100)
    assert obs[1].frame_density == pytest.approx(2 / 100)
    d = aggregate(obs, [1, 2])
    # Eq. 1: mean over pairs of consistent-in-mask / area
    assert d[1].density == pytest.approx((3 / 25 + 2 / 25) / 2)
    assert d[2].density == pytest.approx((1 / 25 + 0 / 25) / 2)
    assert d[1].density_rel == pytest.approx(((3 / 25) / 0.06 + (2 / 25) / 0.02) / 2)
    assert d[2].density_rel == pytest.approx(((1 / 25) / 0.06 + 0.0) / 2)
    # ratio pooled over pairs
    assert d[1].ratio == pytest.approx(5 / 7)
    assert d[2].ratio == pytest.approx(1 / 6)
    assert (d[1].pairs_used, d[1].n_all, d[1].n_cons) == (2, 7, 5)
    # inconsistent matches: inst 1 in pair (0,1) only, inst 2 in both
    assert (d[1].pairs_inconsistent, d[2].pairs_inconsistent) == (1, 2)
    assert (d[1].evidence_pairs, d[2].evidence_pairs) == (1, 2)  # (0, 1) and (1, 2) touch
    assert (d[1].seen_pairs, d[2].seen_pairs) == (2, 2)          # both seen by both pairs


def test_instance_absent_from_a_frame_is_averaged_over_the_pairs_where_it_is_seen():
    m0 = _id_map()
    m1 = _id_map()
    m1[m1 == 2] = 0  # instance 2 not seen in frame 1
    p = _pts([(6, 6), (7, 7)])
    c = np.array([1, 0], bool)
    obs = [observe(0, (0, 1), p, c, m0, 3), observe(1, (1, 2), p, c, m1, 3)]
    d = aggregate(obs, [2])[2]
    assert d.pairs_used == 1
    assert d.density == pytest.approx(1 / 25)  # not (1/25 + 0) / 2


def test_verdicts_per_criterion():
    from dshgs.motion.twoview.density import InstanceDensity

    moving = InstanceDensity(1, 0.001, 0.05, 0.1, 4, 40, 4, pairs_inconsistent=4, evidence_pairs=2)
    textureless = InstanceDensity(2, 0.0001, 0.01, 1.0, 4, 3, 3)  # few matches, all fine
    textured_static = InstanceDensity(3, 0.02, 1.2, 0.95, 4, 400, 380)
    for crit, expect in {
        "density": ["dynamic", "dynamic", "static"],
        "ratio": ["dynamic", "undecided", "static"],
        "both": ["dynamic", "dynamic", "static"],
    }.items():
        p = configure(ClassifyConfig, **{"criterion": crit})
        got = [decide(d, False, p)[0] for d in (moving, textureless, textured_static)]
        assert got == expect, crit
    # the bias set rescues the textureless region under density and both
    for crit in ("density", "both"):
        assert decide(textureless, True, configure(ClassifyConfig, **{"criterion": crit}))[0] == "static"
    assert decide(InstanceDensity(4, np.nan, np.nan, np.nan, 0, 0, 0), False,
                  ClassifyConfig())[0] == "undecided"


def test_a_low_ratio_from_one_flow_is_no_verdict():
    """36 of 40 matches inconsistent, but from pairs that overlap in time (one chained flow's
    failure, as the near floor of the synth still scene): with min_evidence_pairs=2 (the cpu
    profile) undecided under ratio and both when disjoint pairs that saw it found nothing;
    from two disjoint pairs it is evidence, and so is the one reading of an instance only one
    disjoint pair could see; the library default 1 takes any."""
    from dshgs.motion.twoview.density import InstanceDensity, independent_pairs

    assert independent_pairs([(30, 35), (31, 36), (32, 37)]) == 1
    assert independent_pairs([(0, 5), (5, 10), (1, 6)]) == 2  # touching at a frame is apart
    assert independent_pairs([(6, 1), (0, 2), (2, 4), (4, 6)]) == 3
    assert independent_pairs([]) == 0
    # seen by 3 disjoint pairs, inconsistent in 1 of them
    one = InstanceDensity(1, 0.001, 0.05, 0.1, 3, 40, 4, pairs_inconsistent=3, evidence_pairs=1, seen_pairs=3)
    two = dataclasses.replace(one, evidence_pairs=2)
    # a short-lived instance seen by one disjoint pair only: its one reading is all there is
    short = dataclasses.replace(one, seen_pairs=1)
    for crit in ("ratio", "both"):
        p = configure(ClassifyConfig, **{"criterion": crit, "min_evidence_pairs": 2})
        verdict, why = decide(one, False, p)
        assert verdict == "undecided" and "min_evidence_pairs" in why and "1 of the 3" in why, why
        assert decide(two, False, p)[0] == "dynamic"
        assert decide(short, False, p)[0] == "dynamic"      # 4 of 40: Wilson bound 0.23 < 0.5
        tiny = dataclasses.replace(short, n_all=12, n_cons=3)  # 3 of 12: bound 0.54, chance
        verdict, why = decide(tiny, False, p)
        assert verdict == "undecided" and "one reading" in why, why
        assert decide(one, False, dataclasses.replace(p, min_evidence_pairs=1))[0] == "dynamic"


def test_ratio_upper_bound_is_the_wilson_bound():
    from dshgs.motion.twoview.classify import ratio_upper

    assert ratio_upper(0, 4, 2.0) == pytest.approx(0.5)  # (0 + 4/8 + 2*sqrt(4/64)) / (1 + 1)
    assert ratio_upper(4, 40, 2.0) == pytest.approx((0.15 + 2 * np.sqrt(0.0025 * 0.9 + 4 / 6400))
                                                    / 1.1)
    assert ratio_upper(3, 10, 0.0) == pytest.approx(0.3)
    # 22 of 51 consistent (0.43) is not significantly under 0.5; 220 of 510 is
    p = configure(ClassifyConfig, **{"criterion": "ratio", "tau_ratio": 0.5, "ratio_z": 2.0})
    from dshgs.motion.twoview.density import InstanceDensity

    assert decide(InstanceDensity(1, 0.0, 0.0, 22 / 51, 2, 51, 22), False, p)[0] == "static"
    assert decide(InstanceDensity(1, 0.0, 0.0, 0.3, 2, 510, 153, pairs_inconsistent=2,
                                  evidence_pairs=2), False, p)[0] == "dynamic"


def test_low_ratio_pools_the_least_consistent_observations():
    from dshgs.motion.twoview.density import low_ratio

    n_all = np.array([10, 20, 30, 40.0])
    n_cons = np.array([9, 2, 30, 20.0])          # ratios 0.9, 0.1, 1.0, 0.5
    assert low_ratio(n_all, n_cons, 1.0) == (61.0, 100.0)      # plain pooled ratio
    # lowest first: 0.1 (20 matches), 0.5 (40): 60 >= 50 % of 100 -> (2 + 20) / 60
    assert low_ratio(n_all, n_cons, 0.5) == (22.0, 60.0)
    assert low_ratio(n_all, n_cons, 0.1) == (2.0, 20.0)       # one observation at least
    assert low_ratio(np.array([0, 5.0]), np.array([0, 5.0]), 0.5) == (5.0, 5.0)
