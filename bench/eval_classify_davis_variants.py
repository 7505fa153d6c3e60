"""Stage 03 variants on the 8 DAVIS clips, as the pipeline runs them (source max_side 480:
masks, matches and classifier all at 480 px): J and F per clip and variant, pair fits
memoised across variants with the same geometry params.

    .venv/bin/python bench/eval_classify_davis_variants.py CLIPS '{"name": {params, "_deltas": [3]}}'

Upstream cache /tmp/cls/cache/{clip}.npz (ids: classical masks at 480; pairs3/pairs5: dense DIS
matches at 480, 5000 per pair, delta 3 and 5), built with `--build CLIPS` first.
The numbers in bench/results/classify_davis.json come from this script (delta 3).
"""
import sys
if len(sys.argv) > 2 and sys.argv[1] == "--build":
    sys.argv = [sys.argv[0], sys.argv[2]]
    import time, numpy as np
    from pathlib import Path
    from dshgs.masks import load_frames
    from dshgs.match.dense import DenseFlowMatcher
    clips = sys.argv[1].split(',')
    root = Path('/work/shared/data/davis')
    for clip in clips:
        out = Path(f'/tmp/cls/cache/{clip}.npz')
        if out.is_file(): continue
        z = np.load(f'/tmp/dshgs_bench_classify/{clip}_dense_d3_s480.npz', allow_pickle=True)
        ids = z['ids']
        fr = load_frames(sorted((root/clip/'frames').glob('*.jpg')), 480)
        assert fr[0].shape[:2] == ids.shape[1:], (fr[0].shape, ids.shape)
        m = DenseFlowMatcher(max_side=480, num_matches=5000)
        res = {}
        for d in (3, 5):
            pr, tm = [], []
            for i in range(len(fr) - d):
                t0 = time.perf_counter()
                r = m.match(fr[i], fr[i + d], seed=i)
                tm.append(time.perf_counter() - t0)
                pr.append({"i": i, "j": i + d, "ptsA": r.ptsA.astype(np.float32), "ptsB": r.ptsB.astype(np.float32)})
            res[d] = (pr, tm)
        np.savez(out, ids=ids, pairs3=np.array(res[3][0], dtype=object), pairs5=np.array(res[5][0], dtype=object),
                 t_match3=np.array(res[3][1]), t_match5=np.array(res[5][1]), t_masks=float(z['t_masks']))
        print(clip, 'done', np.mean(res[3][1]), flush=True)
    raise SystemExit(0)
import sys, json, time, logging, numpy as np, cv2
from pathlib import Path
import dshgs.classify.classify as C
from dshgs.eval.metrics import jaccard, boundary_f
from dshgs.masks import load_frames
root = Path('/work/shared/data/davis')
_fit = C.fit_pair_model
memo = {}
def fit(ptsA, ptsB, K, **kw):
    key = (ptsA.shape[0], float(ptsA[:7].sum()), float(ptsB[:7].sum()), tuple(sorted(kw.items())))
    if key not in memo:
        memo[key] = _fit(ptsA, ptsB, K, **kw)
    return memo[key]
C.fit_pair_model = fit
clips = sys.argv[1].split(',')
configs = json.loads(sys.argv[2])  # {name: {params..., "_deltas": [3]}}
out = {}
for clip in clips:
    z = np.load(f'/tmp/cls/cache/{clip}.npz', allow_pickle=True)
    ids = list(z['ids'])
    fr = load_frames(sorted((root/clip/'frames').glob('*.jpg')), 480)
    gts = [cv2.imread(str(g), 0) > 127 for g in sorted((root/clip/'masks').glob('*.png'))]
    h, w = fr[0].shape[:2]
    for name, cfg in configs.items():
        cfg = dict(cfg); deltas = cfg.pop('_deltas', [3])
        pairs = [p for d in deltas for p in z[f'pairs{d}']]
        t0 = time.perf_counter()
        res = C.classify_sequence(ids, pairs, None, K_known=False, frame_size=(w, h), image=lambda t: fr[t], params=cfg)
        dt = time.perf_counter() - t0
        J, F = [], []
        for t, g in enumerate(gts):
            m = cv2.resize(res.mask(t).astype(np.uint8), g.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
            J.append(jaccard(m, g)); F.append(boundary_f(m, g))
        out.setdefault(name, {})[clip] = (float(np.mean(J)), float(np.mean(F)))
        print(f'{clip:15s} {name:12s} J {np.mean(J):.3f} F {np.mean(F):.3f}  {dt:.0f}s  worstJ frames {np.argsort(J)[:3].tolist()}', flush=True)
for name, d in out.items():
    print(f'MEAN {name:12s} J {np.mean([v[0] for v in d.values()]):.3f} F {np.mean([v[1] for v in d.values()]):.3f} over {len(d)}')
