"""Stage 02's entry point: match every pair (t, t + Δt) of a clip and write the pair files.

    counts = run(inputs, out, cfg, ctx)      # inputs["source"]; cfg: MatchConfig

Formats: docs/formats.md and pairs.py (read back by dshgs.artifacts.read_pairs).
"""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .. import artifacts, io
from ..errors import DshgsError
from ..geometry import epipolar
from . import make_matcher, pair_filename, pairs_for, resolve_backend, write_pair
from .config import MatchConfig
from .viz import draw_matches


def run(inputs: dict[str, Path], out: Path, cfg: MatchConfig, ctx) -> dict:
    """Stage 02 (the one contract, dshgs.stage): match the source's frame pairs, write the artifact."""
    K, _ = artifacts.known_K(artifacts.camera(inputs["source"]))
    return match_sequence(artifacts.frames(inputs["source"]), K, cfg, Path(out), device=ctx.device,
                          log=ctx.log, progress=ctx.progress)


def match_sequence(frames: list[Path], K: np.ndarray | None, conf: MatchConfig, out: Path, *,
                   device: str = "cpu", log: logging.Logger | None = None,
                   progress: Callable | None = None) -> dict:
    """Writes out/pairs/*.npz, pairs.json and matches.png; returns the manifest counts.
    K: the source's intrinsics (for the picture's epipolar check), or None."""
    log = log or logging.getLogger("dshgs.match")
    progress = progress or (lambda it, total=None, desc=None: it)
    T = len(frames)
    if T < 2:
        raise DshgsError(f"{frames[0].parent if frames else 'source/frames'} holds {T} frame(s); stage 02 "
                         "needs at least 2 (check the source's start/end/stride)")
    cache: dict[int, np.ndarray] = {}

    def image(t: int) -> np.ndarray:
        if t not in cache:
            cache[t] = io.read_image(frames[t])
        return cache[t]

    name, why = resolve_backend(conf.backend, conf.mode, conf.roma_weights, conf.dinov2_weights)
    step, hop = None, 1
    if conf.delta == "auto":
        from .delta import auto_delta

        # the dense backend composes flows: a Δt beyond delta_max is chained in hops
        delta, step, hop = auto_delta(T, image, conf, chained=name == "dense" and bool(conf.chain))
        cache.clear()
        log.info("02_roma: delta auto: the camera image moves %.2f%% of the frame per frame "
                 "(median probe flow) -> delta=%d (target %.1f%%; cap delta_max %d, or "
                 "delta_span %.2f of %d frames for a moving camera)", 100 * step, delta,
                 100 * float(conf.delta_target), int(conf.delta_max), float(conf.delta_span), T)
    else:
        delta = int(conf.delta)
    if delta >= T:
        log.warning("02_roma: delta=%d but only %d frames; using delta=%d", delta, T, T - 1)
        delta = T - 1
    if hop > 1:
        log.info("02_roma: delta beyond delta_max %d: chained in hops of %d frames (%.2f%% of the frame "
                 "each; chain_step %.1f%%) -> delta=%d", int(conf.delta_max), hop, 100 * hop * step,
                 100 * float(conf.chain_step), delta)
    pairs = pairs_for(T, delta, int(conf.stride))
    log.info("02_roma: matcher %s (%s); %d pairs, delta=%d, stride=%d", name, why, len(pairs), delta, conf.stride)
    matcher = make_matcher(name, **conf.matcher_conf(name, device), **({"hop": hop} if hop > 1 else {}))

    (out / "pairs").mkdir(parents=True, exist_ok=True)
    counts, show = [], len(pairs) // 2
    t0 = time.perf_counter()
    for k, (i, j) in enumerate(progress(pairs, total=len(pairs), desc="02_roma match")):
        for old in [t for t in cache if t < i]:  # pairs come in order of i: drop the past
            del cache[old]
        res = matcher.match_in_sequence(i, j, image, seed=int(conf.seed) + i)
        write_pair(out / "pairs" / pair_filename(i, j), res, i, j)
        counts.append(len(res))
        if k == show:
            _picture(out / "matches.png", image(i), image(j), res, i, j, K, log)
    seconds = time.perf_counter() - t0
    if min(counts) < 8:
        few = [pairs[k] for k, c in enumerate(counts) if c < 8]
        log.warning("02_roma: %d pair(s) with fewer than 8 matches (e.g. %s): textureless "
                    "or too different frames; the classifier will skip them", len(few), few[0])
    io.write_json(out / "pairs.json", {
        "backend": name, "pairs": [[i, j] for i, j in pairs], "delta": delta, "motion_per_frame": step,
        "hop": hop, "stride": int(conf.stride), "num_matches": counts})
    return {"backend": name, "pairs": len(pairs), "delta": delta, "motion_per_frame": step, "hop": hop,
            "matches_per_pair": float(np.mean(counts)), "pairs_per_second": len(pairs) / max(seconds, 1e-9)}


def _picture(path: Path, a: np.ndarray, b: np.ndarray, res, i: int, j: int, K, log) -> None:
    """matches.png of the middle pair, green = consistent with the essential matrix of
    the source's K (a guess when K_source says so), red = not; says the inlier ratio."""
    inliers = None
    if K is not None and len(res) >= 5:
        _, inliers = epipolar.estimate_essential(res.ptsA, res.ptsB, np.asarray(K), 1.0)
        log.info("02_roma: pair (%d, %d): %d matches, %.0f%% consistent with one essential matrix (1 px)",
                 i, j, len(res), 100 * inliers.mean())
    io.write_image(path, draw_matches(a, b, res, inliers=inliers))
