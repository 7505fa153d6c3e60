"""Choosing Δt from the video itself: the frame interval whose image motion is a set fraction
of the frame.

Why: the epipolar test needs enough motion between the two frames (a moving object's residual
grows with Δt) but the matcher fails beyond some motion (large displacements on repeated
texture give coherent wrong matches that read as "dynamic"). A fixed Δt cannot serve a slow
hand-held clip and a fast drive at once; the motion per frame, measured once, can.

    delta, step = choose_delta(T, image, target_frac=0.03, delta_max=5, delta_span=0.1)
    delta, hop = hop_for(delta, step, delta_max=5, chain_step=0.01)   # a chained dense matcher

`step` is the median optical-flow magnitude between consecutive frames as a fraction of the
longer side (median over every pixel of a few probe pairs, DIS flow at 256 px); delta =
round(target_frac / step), clipped to [1, cap] and to T - 1, where the cap is the larger of
delta_max and delta_span x (T - 1). A fixed camera gets delta_max: its background never moves,
so only the object's motion grows with Δt; a camera too slow to move half the target within
delta_span x (T - 1) frames counts as fixed.

Why a cap that may grow with the clip (delta_span > 0): a slow camera over many frames (a 60 fps
clip, a slow pan) needs a long Δt before the pair has any baseline; at the fixed cap of 5 a
600-frame clip moving 0.04 % per frame gets pairs with 0.2 % motion, which stage 03 takes for
a camera that does not translate (every pair "homography"). On DAVIS the span (0.1) changes
only camel (0.44 % per frame: Δt 5 -> 7, in hops of 2 -> 6; stage 03's J 0.758 -> 0.769).

Hops: a long Δt must not be a chain of single-frame steps. A step that moves 0.04 % of the
frame is below what DIS resolves, and a slow mover's flow is smoothed into the background's
at every step (synth courtyard, 600 frames at 256x144, 0.037 % per frame, Δt 60, stage 03's J
on frames 0-199): 60 one-frame steps J 0.11, hops of 10 frames 0.17, 12: 0.43, 15: 0.59,
20: 0.84, 30: 0.87, one direct DIS call 0.81 (Δt 5 of one-frame steps, the old default: 0.11).
So when Δt exceeds delta_max, the chain's steps are hops of the frames that move `chain_step`
(1 %) of the frame, and Δt is a whole number of hops (hop_for). A Δt within delta_max keeps
one-frame steps, as measured on the courtyard and DAVIS (dense.py's docstring).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

PROBE_SIDE = 256  # px: the probe flow's working size (motion is measured relative to the side)


def motion_per_frame(T: int, image: Callable[[int], np.ndarray], probes: int = 6) -> float:
    """Median |flow| between frames t and t+1 over `probes` evenly spaced t, as a fraction of
    the longer side. image: t -> uint8 RGB [H,W,3]."""
    import cv2

    from .base import resize_max_side, to_gray, to_uint8_rgb

    if T < 2:
        return 0.0
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)

    def gray(im: np.ndarray) -> np.ndarray:
        return to_gray(resize_max_side(to_uint8_rgb(im), PROBE_SIDE)[0])

    steps = []
    for t in np.unique(np.linspace(0, T - 2, min(probes, T - 1)).round().astype(int)):
        a, b = gray(image(int(t))), gray(image(int(t) + 1))
        flow = dis.calc(a, b, None)
        steps.append(float(np.median(np.linalg.norm(flow, axis=2))) / max(a.shape))
    return float(np.median(steps))


def choose_delta(T: int, image: Callable[[int], np.ndarray], target_frac: float = 0.03,
                 delta_max: int = 5, delta_span: float = 0.1, probes: int = 6) -> tuple[int, float]:
    """(delta, step): the interval whose median motion is closest to `target_frac` of the
    longer side (see the module docstring)."""
    step = motion_per_frame(T, image, probes)
    return delta_for_step(T, step, target_frac, delta_max, delta_span), step


def delta_for_step(T: int, step: float, target_frac: float = 0.03, delta_max: int = 5,
                   delta_span: float = 0.1) -> int:
    """The rule of choose_delta for a measured motion per frame `step`."""
    fixed = max(1, min(int(delta_max), T - 1))
    if step <= 1e-9:
        return fixed
    span = int(delta_span * (T - 1))
    # A camera that cannot move half the target within the span is as good as still: the longer
    # Δt would buy no baseline, only more deformation of the movers (DAVIS breakdance, 0.02 %
    # per frame: J 0.29 at Δt 5, 0.23 at 8).
    hi = max(1, min(max(int(delta_max), span), T - 1)) if step * span >= 0.5 * target_frac else fixed
    return int(np.clip(round(target_frac / step), 1, hi))


def hop_for(delta: int, step: float, delta_max: int = 5, chain_step: float = 0.01) -> tuple[int, int]:
    """(delta, hop): the frames per chain step for pairs `delta` apart on a clip moving `step`
    (fraction of the longer side) per frame, and delta cut to a whole number of hops (module
    docstring). Within delta_max, or without measured motion: one-frame steps."""
    if delta <= int(delta_max) or step <= 1e-9:
        return int(delta), 1
    hop = int(np.clip(round(chain_step / step), 1, delta))
    return (delta // hop) * hop, hop


def auto_delta(T: int, image: Callable[[int], np.ndarray], conf=None, chained: bool = True
               ) -> tuple[int, float, int]:
    """(delta, step, hop) as stage 02's `delta: auto` picks them with MatchConfig `conf`
    (default: its defaults); chained: the matcher composes flows (the dense backend with
    `chain`), so a Δt beyond delta_max gets hops (hop 1 otherwise)."""
    from .config import MatchConfig

    conf = conf or MatchConfig()
    delta, step = choose_delta(T, image, float(conf.delta_target), int(conf.delta_max), float(conf.delta_span))
    hop = 1
    if chained:
        delta, hop = hop_for(delta, step, int(conf.delta_max), float(conf.chain_step))
    return delta, step, hop
