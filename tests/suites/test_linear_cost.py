"""Issue 20, linear cost: the steps that held [frames, instances] tables or all-pairs
distances give the same numbers as those dense definitions (written out here as the
references) and no longer allocate anything that grows with frames x instances.

- gaussians4d.init.knn_spacing: the k-d tree against the float64 all-pairs distances;
- classify.density.aggregate (Eq. 1), classify.propagate, classify.fine.fine_masks and
  classify.quantile_per_id (the bias quantile): against their dense forms, bitwise;
- a clip whose instance ids run into the millions (ids accumulate over a long clip): the
  dense forms would need gigabytes, these run in a few MB.
"""
from __future__ import annotations

import numpy as np
import pytest

from dshgs.motion.twoview.classify import quantile_per_id
from dshgs.motion.twoview.density import aggregate, ids_at, low_ratio, observe
from dshgs.motion.twoview.fine import candidates, fine_masks, window_ratio
from dshgs.motion.twoview.propagate import propagate
from dshgs.gaussians4d.init import knn_spacing

from knn_reference import brute_force


# --- references: the dense definitions --------------------------------------------------
def dense_aggregate(frames, ids: list[int], n_ids: int, quantile: float) -> dict:
    """Eq. 1 from dense [n_ids] count vectors per observation. frames: (frame, pair,
    points, consistent, id_map)."""
    rows = []
    for f, pair, pts, cons, idm in frames:
        k = ids_at(pts, idm)
        area = np.bincount(idm.ravel().astype(np.int64), minlength=n_ids)[:n_ids].astype(np.float64)
        rows.append((f, pair, area, np.bincount(k, minlength=n_ids)[:n_ids].astype(np.float64),
                     np.bincount(k[cons], minlength=n_ids)[:n_ids].astype(np.float64),
                     float(cons.sum()) / idm.size))
    out = {}
    for k in ids:
        dens, rel, alls, conss, per = [], [], [], [], []
        for f, pair, area, n_all, n_cons, fd in rows:
            if area[k] <= 0:
                continue
            d = n_cons[k] / area[k]
            dens.append(d)
            rel.append(d / fd if fd > 0 else 0.0)
            alls.append(n_all[k])
            conss.append(n_cons[k])
            per.append((pair[0], pair[1], f, float(d)))
        c, a = low_ratio(np.array(alls), np.array(conss), quantile) if alls else (0.0, 0.0)
        out[k] = (float(np.mean(dens)) if dens else np.nan, float(np.mean(rel)) if rel else np.nan,
                  float(c / a) if a > 0 else np.nan, len(dens), int(a), int(c), per)
    return out


def dense_propagate(masks, links, id_maps, n_ids, min_votes=8, min_frac=0.5):
    T = len(masks)
    votes, dyn = np.zeros((T, n_ids)), np.zeros((T, n_ids))
    for i, j, a, b in links:
        for src, dst, ps, pd in ((i, j, a, b), (j, i, b, a)):
            h, w = masks[src].shape
            col = np.clip(np.floor(ps[:, 0]).astype(np.int64), 0, w - 1)
            row = np.clip(np.floor(ps[:, 1]).astype(np.int64), 0, h - 1)
            k = ids_at(pd, id_maps[dst])
            votes[dst] += np.bincount(k, minlength=n_ids)[:n_ids]
            dyn[dst] += np.bincount(k[masks[src][row, col]], minlength=n_ids)[:n_ids]
    out, added = [], 0
    for t in range(T):
        ok = (votes[t] >= min_votes) & (dyn[t] >= min_frac * np.maximum(votes[t], 1))
        ok[0] = False
        ids = id_maps[t]
        already = np.bincount(ids[masks[t]].ravel().astype(np.int64), minlength=n_ids)[:n_ids]
        area = np.bincount(ids.ravel().astype(np.int64), minlength=n_ids)[:n_ids]
        new = np.flatnonzero(ok & (already < 0.5 * np.maximum(area, 1)))
        added += len(new)
        out.append(masks[t] | np.isin(ids, new))
    return out, added


def dense_fine(id_maps, sides, n_ids, image, superpixel_px, window, shrink, tau_ratio, gate,
               static_ratio=1.01, static_matches=5):
    T = len(id_maps)
    n_all, n_cons = np.zeros((T, n_ids)), np.zeros((T, n_ids))
    for t in range(T):
        for pts, cons in sides[t]:
            k = ids_at(pts, id_maps[t])
            n_all[t] += np.bincount(k, minlength=n_ids)[:n_ids]
            n_cons[t] += np.bincount(k[cons], minlength=n_ids)[:n_ids]
    prior = window_ratio(n_all, n_cons, window)
    masks, dyn_area, area, static = [], np.zeros(n_ids), np.zeros(n_ids), []
    for t in range(T):
        idm = id_maps[t].astype(np.int64)
        h, w = idm.shape
        cand, inst = candidates(image(t), idm, superpixel_px, n_ids)   # unchanged by the change
        C = len(inst)
        ca, cc = np.zeros(C), np.zeros(C)
        for pts, cons in sides[t]:
            c = ids_at(pts, cand)
            ok = (pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)
            ca += np.bincount(c[ok], minlength=C)[:C]
            cc += np.bincount(c[ok & cons], minlength=C)[:C]
        r = (cc + shrink * prior[t, inst]) / (ca + shrink)
        m = ((r < tau_ratio) & (inst > 0) & (prior[t, inst] < gate))[cand]
        masks.append(m)
        static.append(((ca >= static_matches) & (cc >= static_ratio * np.maximum(ca, 1)))[cand])
        area += np.bincount(idm.ravel(), minlength=n_ids)[:n_ids]
        dyn_area += np.bincount(idm[m], minlength=n_ids)[:n_ids]
    return masks, dyn_area, area, static


# --- a small clip: drifting ids that appear and vanish over time --------------------------
def clip(T=14, h=40, w=56, seed=0, id_base=0):
    """id maps whose blocks carry ids that change over time (new ids keep appearing, as in
    a long clip), id 0 somewhere; pairs (t, t+1), (t, t+2) with random matches, ~30 %
    inconsistent; random images for the superpixels."""
    rng = np.random.default_rng(seed)
    id_maps = []
    for t in range(T):
        m = np.zeros((h, w), np.uint32)
        for by in range(0, h, 10):
            for bx in range(0, w, 14):
                m[by:by + 10, bx:bx + 14] = id_base + 1 + (by // 10) * 4 + bx // 14 + 3 * (t // 3) \
                    if rng.random() > 0.1 else 0
        id_maps.append(m)
    pairs = []
    for t in range(T):
        for dt in (1, 2):
            if t + dt < T:
                n = int(rng.integers(60, 200))
                a = rng.uniform(-2, [w + 2, h + 2], (n, 2))    # a few fall outside the image
                b = np.clip(a + rng.normal(0, 1.5, (n, 2)), 0, [w - 0.01, h - 0.01])
                pairs.append((t, t + dt, a, b, rng.random(n) > 0.3))
    images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(T)]
    masks = [rng.random((h, w)) > 0.8 for _ in range(T)]
    return id_maps, pairs, images, masks


def test_knn_spacing_is_3dgs_scale_from_the_kd_tree():
    rng = np.random.default_rng(0)
    for p in (rng.normal(size=(1200, 3)) * [3.0, 1.0, 0.1], rng.uniform(-1, 1, (50, 3))):
        got = knn_spacing(p)
        assert got.dtype == np.float32 and got.shape == (len(p),)
        np.testing.assert_allclose(got, brute_force(p, 3), rtol=1e-6)
    assert knn_spacing(np.zeros((1, 3))).tolist() == [pytest.approx(0.01)]
    assert knn_spacing(np.zeros((0, 3))).shape == (0,)


@pytest.mark.parametrize("quantile", [1.0, 0.5])
def test_aggregate_equals_the_dense_eq1(quantile):
    id_maps, pairs, _, _ = clip()
    n_ids = int(max(m.max() for m in id_maps)) + 1
    frames = []
    for i, j, a, b, cons in pairs:
        frames += [(i, (i, j), a, cons, id_maps[i]), (j, (i, j), b, cons, id_maps[j])]
    obs = [observe(f, pr, pts, c, idm, n_ids) for f, pr, pts, c, idm in frames]
    ids = sorted({int(k) for m in id_maps for k in np.unique(m) if k}) + [n_ids + 5]  # one never seen
    got = aggregate(obs, ids, quantile)
    want = dense_aggregate(frames, ids, n_ids + 6, quantile)
    for k in ids:
        d = got[k]
        # bitwise (NaN where never seen)
        np.testing.assert_equal((d.density, d.density_rel, d.ratio, d.pairs_used, d.n_all, d.n_cons,
                                 d.per_pair), want[k])
    assert sum(got[k].pairs_used for k in ids) > 100


def test_propagate_equals_the_dense_form():
    id_maps, pairs, _, masks = clip(seed=1)
    n_ids = int(max(m.max() for m in id_maps)) + 1
    links = [(i, j, a, b) for i, j, a, b, _ in pairs]
    for min_votes, min_frac in ((8, 0.5), (3, 0.2)):
        got, added = propagate(masks, links, id_maps, (1.0, 1.0), min_votes, min_frac)
        want, added_ref = dense_propagate(masks, links, id_maps, n_ids, min_votes, min_frac)
        assert added == added_ref
        assert all(np.array_equal(g, w) for g, w in zip(got, want))
    assert added > 5   # the case exercises propagation


def test_fine_masks_equal_the_dense_form():
    id_maps, pairs, images, _ = clip(seed=2)
    n_ids = int(max(m.max() for m in id_maps)) + 1
    sides = [[] for _ in id_maps]
    for i, j, a, b, cons in pairs:
        sides[i].append((a, cons))
        sides[j].append((b, cons))
    kw = dict(superpixel_px=8, window=2, shrink=3.0, tau_ratio=0.75, gate=0.95)
    got = fine_masks(id_maps, sides, n_ids, images.__getitem__, (1.0, 1.0), **kw)
    want = dense_fine(id_maps, sides, n_ids, images.__getitem__, **kw)
    for g, w in zip(got[0] + got[3], want[0] + want[3]):
        assert np.array_equal(g, w)
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_array_equal(got[2], want[2])
    assert sum(m.sum() for m in got[0]) > 0   # some candidates are dynamic


def test_quantile_per_id_equals_nanquantile_over_the_dense_table():
    rng = np.random.default_rng(3)
    n_ids, F = 60, 9
    table = np.full((F, n_ids), np.nan)
    ids, vals = [], []
    for f in range(F):
        present = np.sort(rng.choice(n_ids - 5, size=20, replace=False))   # the last ids never
        table[f, present] = rng.random(20)
        ids.append(present)
        vals.append(table[f, present])
    seen = np.isfinite(table).any(0)
    for q in (0.0, 0.3, 0.5, 1.0):
        want = np.zeros(n_ids)
        want[seen] = np.nanquantile(table[:, seen], q, axis=0)
        np.testing.assert_array_equal(quantile_per_id(ids, vals, n_ids, q), want)


def test_ids_in_the_millions_allocate_nothing_per_frame_and_id():
    """A long clip's ids run high; [frames, n_ids] float tables would need 28 frames x 4e6
    ids x 8 B = 0.9 GB each (several of them). The sparse forms need only [n_ids] vectors
    (fine's areas) and what each frame holds."""
    import tracemalloc

    id_maps, pairs, images, masks = clip(T=28, seed=4, id_base=4_000_000)
    n_ids = int(max(m.max() for m in id_maps)) + 1
    links = [(i, j, a, b) for i, j, a, b, _ in pairs]
    sides = [[] for _ in id_maps]
    obs = []
    for i, j, a, b, cons in pairs:
        sides[i].append((a, cons))
        sides[j].append((b, cons))
        obs.append(observe(i, (i, j), a, cons, id_maps[i], n_ids))
    tracemalloc.start()
    ids = sorted({int(k) for m in id_maps for k in np.unique(m) if k})
    dens = aggregate(obs, ids)
    _, added = propagate(masks, links, id_maps, (1.0, 1.0), n_ids=n_ids)
    fine = fine_masks(id_maps, sides, n_ids, images.__getitem__, (1.0, 1.0), superpixel_px=8,
                      window=2, shrink=3.0, tau_ratio=0.75, gate=0.95)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 6 * 8 * n_ids          # a few [n_ids] vectors, never [T, n_ids]
    assert sum(d.pairs_used for d in dens.values()) > 100 and added >= 0
    assert fine[2].sum() == sum(m.size for m in id_maps)
