"""Stage 02: matches between frames t and t + Δt (paper §3.1, "Matching-based classifier").

For every pair (t, t + delta), t = 0, stride, 2 stride, ...: matches with a certainty,
sampled by certainty as RoMa does; dense backends also keep a low-resolution warp.
Formats: stages/02_roma/README.md and lib/dshgs/match/pairs.py.
"""
from __future__ import annotations

import time

import numpy as np

from dshgs import io
from dshgs.errors import DshgsError
from dshgs.geometry import epipolar
from dshgs.match import make_matcher, pair_filename, pairs_for, resolve_backend, write_pair
from dshgs.match.viz import draw_matches

VERSION = 3
INPUTS = ["source"]
OUTPUTS = ["pairs/", "pairs.json", "matches.png"]
PARAMS = {
    "backend": "auto",        # auto | roma | classical (auto: roma when romatch + weights)
    "mode": "dense",          # classical: dense (DIS flow, FB certainty) | sparse (SIFT)
    "delta": "auto",          # Δt: a pair is (t, t + delta); auto: the interval whose median
    "delta_target": 0.03,     #   motion is this fraction of the longer side (probe flow),
    "delta_max": 5,           #   at most delta_max (see lib/dshgs/match/delta.py)
    "stride": 1,              # a pair starts every `stride` frames
    "num_matches": 5000,      # per pair: drawn by certainty (dense, roma); at most (sparse)
    "ratio": 0.8,             # sparse: Lowe's ratio test
    "max_side": 1024,         # classical: match on a copy downscaled to this side (0 = full)
    "fb_sigma": 0.25,         # dense: FB error (px at the matching size) where certainty = 0.61
    "chain": True,            # dense: compose consecutive frames' flows for Δt > 1 (large
                              #   motion in small steps; see lib/dshgs/match/dense.py)
    "warp_side": 128,         # max side of the stored low-resolution warp (dense, roma)
    "roma_weights": "",       # roma_outdoor.pth; "" = not configured (never downloaded)
    "dinov2_weights": "",     # dinov2_vitl14_pretrain.pth
    "roma_coarse_res": 560,   # RoMa's working resolutions (multiples of 14)
    "roma_upsample_res": 864,
    "seed": 0,                # sampling seed (pair (i, j) uses seed + i)
}


def check_params(params: dict) -> None:
    """delta is "auto" or an integer >= 1; delta_target in (0, 1); delta_max >= 1."""
    d = params.get("delta", "auto")
    if d != "auto" and (isinstance(d, bool) or not isinstance(d, int) or d < 1):
        raise DshgsError(f"02_roma param delta={d!r}: use auto or an integer >= 1 "
                         "(e.g. --set 02_roma.delta=3)")
    if not 0 < float(params.get("delta_target", 0.03)) < 1:
        raise DshgsError(f"02_roma param delta_target={params['delta_target']!r} must be in "
                         "(0, 1) (a fraction of the frame's longer side)")
    if int(params.get("delta_max", 5)) < 1:
        raise DshgsError(f"02_roma param delta_max={params['delta_max']!r} must be >= 1")


def _matcher_conf(name: str, p: dict, device: str) -> dict:
    if name == "sift":
        return {"max_side": p["max_side"], "ratio": p["ratio"], "num_matches": p["num_matches"]}
    if name == "dense":
        return {"max_side": p["max_side"], "num_matches": p["num_matches"],
                "fb_sigma": p["fb_sigma"], "warp_side": p["warp_side"], "seed": p["seed"],
                "chain": bool(p["chain"])}
    return {"roma_weights": p["roma_weights"], "dinov2_weights": p["dinov2_weights"],
            "num_matches": p["num_matches"], "coarse_res": p["roma_coarse_res"],
            "upsample_res": p["roma_upsample_res"], "warp_side": p["warp_side"],
            "device": device, "seed": p["seed"]}


def run(ctx) -> dict:
    p = ctx.params
    frames = ctx.frames
    T = len(frames)
    if T < 2:
        raise DshgsError(f"{ctx.source_dir}/frames holds {T} frame(s); stage 02 needs at least "
                         "2 (check the source's start/end/stride)")
    cache: dict[int, np.ndarray] = {}

    def image(t: int) -> np.ndarray:
        if t not in cache:
            cache[t] = io.read_image(frames[t])
        return cache[t]

    step = None
    if p["delta"] == "auto":
        from dshgs.match.delta import choose_delta

        delta, step = choose_delta(T, image, float(p["delta_target"]), int(p["delta_max"]))
        cache.clear()
        ctx.log.info("02_roma: delta auto: the camera image moves %.2f%% of the frame per frame "
                     "(median probe flow) -> delta=%d (target %.1f%%, at most %d)", 100 * step,
                     delta, 100 * float(p["delta_target"]), int(p["delta_max"]))
    else:
        delta = int(p["delta"])
    if delta >= T:
        ctx.log.warning("02_roma: delta=%d but only %d frames; using delta=%d", delta, T, T - 1)
        delta = T - 1
    pairs = pairs_for(T, delta, int(p["stride"]))
    name, why = resolve_backend(p["backend"], p["mode"], p["roma_weights"], p["dinov2_weights"])
    ctx.log.info("02_roma: matcher %s (%s); %d pairs, delta=%d, stride=%d", name, why,
                 len(pairs), delta, p["stride"])
    matcher = make_matcher(name, **_matcher_conf(name, p, ctx.device))

    (ctx.out / "pairs").mkdir(parents=True, exist_ok=True)
    counts, show = [], len(pairs) // 2
    t0 = time.perf_counter()
    for k, (i, j) in enumerate(ctx.progress(pairs, total=len(pairs), desc="02_roma match")):
        for old in [t for t in cache if t < i]:  # pairs come in order of i: drop the past
            del cache[old]
        if hasattr(matcher, "match_in_sequence"):
            res = matcher.match_in_sequence(i, j, image, seed=int(p["seed"]) + i)
        else:
            res = matcher.match(image(i), image(j), seed=int(p["seed"]) + i)
        write_pair(ctx.out / "pairs" / pair_filename(i, j), res, i, j)
        counts.append(len(res))
        if k == show:
            _picture(ctx, image(i), image(j), res, i, j)
    seconds = time.perf_counter() - t0
    if min(counts) < 8:
        few = [pairs[k] for k, c in enumerate(counts) if c < 8]
        ctx.log.warning("02_roma: %d pair(s) with fewer than 8 matches (e.g. %s): textureless "
                        "or too different frames; the classifier will skip them", len(few),
                        few[0])
    io.write_json(ctx.out / "pairs.json", {
        "backend": name, "pairs": [[i, j] for i, j in pairs], "delta": delta,
        "motion_per_frame": step,
        "stride": int(p["stride"]), "num_matches": counts})
    return {"backend": name, "pairs": len(pairs), "delta": delta, "motion_per_frame": step,
            "matches_per_pair": float(np.mean(counts)),
            "pairs_per_second": len(pairs) / max(seconds, 1e-9)}


def _picture(ctx, a: np.ndarray, b: np.ndarray, res, i: int, j: int) -> None:
    """matches.png of the middle pair, green = consistent with the essential matrix of
    the source's K (a guess when K_source says so), red = not; says the inlier ratio."""
    inliers = None
    K = ctx.camera.get("K")
    if K is not None and len(res) >= 5:
        _, inliers = epipolar.estimate_essential(res.ptsA, res.ptsB, np.asarray(K), 1.0)
        ctx.log.info("02_roma: pair (%d, %d): %d matches, %.0f%% consistent with one "
                     "essential matrix (1 px)", i, j, len(res), 100 * inliers.mean())
    io.write_image(ctx.out / "matches.png", draw_matches(a, b, res, inliers=inliers))
