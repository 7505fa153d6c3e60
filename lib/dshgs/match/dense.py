"""Dense classical matcher: DIS optical flow (OpenCV) both ways, forward-backward
consistency as a per-pixel certainty, then N matches drawn by certainty as RoMa's
`sample()` does. No weights.

Good at: a match candidate at every pixel, also in low-texture regions (the flow is
propagated there), with a certainty that drops at occlusions, at the image border and
where the two directions disagree; a dense warp for the classifier. Fast.
Bad at: optical flow assumes small motion and brightness constancy, so wide baselines,
large rotations and fast objects fail (certainty then drops, or worse, the flow is
smoothly wrong and consistent both ways); in textureless areas the flow is interpolated,
so a match there is a guess that happens to be consistent; matches are on a pixel lattice
of the matching resolution (accuracy ~ a fraction of a pixel at that resolution).

Frames far apart in a video (Δt > 1): `match_in_sequence` composes the flows of consecutive
frames (t -> t+1 -> ... -> t+Δt, and back) instead of asking DIS for one large
displacement. Each step is small, so DIS's gross failures at large motion (coherent wrong
flow on repeated texture, which reads as "dynamic" downstream) mostly vanish: on the synth
courtyard (256x144, Δt 3) static pixels off by > 3 px fall from 25 % to 2 %, and each step
is computed once and shared by the Δt pairs that span it (the same DIS calls as direct).
A pixel whose chain leaves the image, or is occluded on the way (forward-backward
disagreement of the composed flows), gets a low certainty as in the direct case.

The pairs of a clip are a window [i, i + Δt) of steps sliding forward, and composition is
associative, so each direction keeps a two-stack queue of partial compositions
(`SlidingChain`): about three compositions per pair whatever Δt, not Δt (a 600-frame clip
at Δt 59 spent 230 ms a pair composing, three quarters of stage 02), with O(Δt) flows held.
The grouping differs from composing step after step only by where the composed flows are
interpolated (sub-pixel on smooth motion).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from .base import (MatchResult, grid_centres, grid_shape, resize_max_side,
                   sample_by_certainty, to_gray, to_uint8_rgb)

PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass
class DenseFlowMatcher:
    """max_side:    images are downscaled so that max(H, W) <= max_side (0 = full size).
    num_matches: matches drawn per pair.
    fb_sigma:    certainty = exp(-e^2 / (2 sigma^2)), e = forward-backward error in pixels
                 at the matching resolution.
    sample_thresh: certainties above it count as 1 when sampling (RoMa's rule).
    preset:      DIS preset, "ultrafast" | "fast" | "medium".
    warp_side:   max side of the stored low-resolution warp grid.
    pad:         pixels of replicated border added around both images for the flow
                 (0 = none, the default; see flow_and_certainty).
    finest_scale: DIS's finest pyramid level of the patch search (0 = full resolution);
                 -1 = auto: 0 up to 640 px (on a 256x144 synthetic scene it cut matches
                 off by > 3 px from 3.0% to 1.1%), the preset's 1 above (same accuracy on
                 KITTI at 1024 px, 2.5x faster).
    seed:        seed of the sampling when `match` is given none (each call starts afresh,
                 so a pair's matches do not depend on which pairs came before).
    chain:       match_in_sequence composes the flows of consecutive frames (module docstring);
                 False = one DIS call per direction as in `match`.
    hop:         frames per step of a chain (1: consecutive frames); a pair (i, j) with
                 (j - i) a multiple of hop composes the flows i -> i+hop -> ... -> j, for a
                 slow clip whose single-frame steps move less than DIS resolves (match.delta)."""

    max_side: int = 1024
    num_matches: int = 5000
    fb_sigma: float = 0.25
    sample_thresh: float = 0.05
    preset: str = "medium"
    warp_side: int = 128
    pad: int = 0
    finest_scale: int = -1
    seed: int = 0
    chain: bool = True
    hop: int = 1
    name: str = "dense"
    dense: bool = True
    _steps: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    _grays: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    _chains: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.preset not in PRESETS:
            from ..errors import DshgsError

            raise DshgsError(f"02_roma: DIS preset {self.preset!r} is unknown; use one of "
                             f"{sorted(PRESETS)}")
        self._dis = cv2.DISOpticalFlow_create(PRESETS[self.preset])

    def _flow(self, gray_a: np.ndarray, gray_b: np.ndarray) -> np.ndarray:
        """DIS flow [h,w,2] A -> B (pixel index units) at the matching resolution."""
        h, w = gray_a.shape
        fs = self.finest_scale if self.finest_scale >= 0 else (0 if max(h, w) <= 640 else 1)
        self._dis.setFinestScale(int(fs))
        p = int(self.pad)
        if p > 0:
            # DIS is unreliable within ~a coarse patch of the image border (on a zoom pair:
            # 72% of the bottom rows off by > 1 px, 1% with 32 px of replicated border).
            # Off by default: on KITTI the padding made border matches certain but wrong
            # (streaks of replicated pixels), while without it the FB check drops them.
            def padded(g):
                return cv2.copyMakeBorder(g, p, p, p, p, cv2.BORDER_REPLICATE)
            return np.ascontiguousarray(
                self._dis.calc(padded(gray_a), padded(gray_b), None)[p:p + h, p:p + w])
        return np.ascontiguousarray(self._dis.calc(gray_a, gray_b, None))

    def flow_and_certainty(self, gray_a: np.ndarray, gray_b: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
        """Forward flow [h,w,2] (pixel index units, A -> B) and its certainty [h,w] in [0,1].

        Both images must have the same size (the matching resolution)."""
        return self._certainty(self._flow(gray_a, gray_b), self._flow(gray_b, gray_a))

    def _certainty(self, fwd: np.ndarray, bwd: np.ndarray, lost: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
        """(fwd, certainty [h,w]) from the forward-backward error; `lost` [h,w] bool marks
        pixels whose chain left the image on the way (certainty 0)."""
        h, w = fwd.shape[:2]
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        tx, ty = gx + fwd[..., 0], gy + fwd[..., 1]
        back = cv2.remap(bwd, tx, ty, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        err = np.linalg.norm(fwd + back, axis=-1)
        cert = np.exp(-0.5 * (err / self.fb_sigma) ** 2)
        # A target outside image B (continuous extent [-0.5, w-0.5) in index units) has no
        # match there at all, whatever the flow says.
        inside = (tx >= -0.5) & (tx < w - 0.5) & (ty >= -0.5) & (ty < h - 0.5)
        cert[~inside] = 0.0
        if lost is not None:
            cert[lost] = 0.0
        return fwd, cert.astype(np.float32)

    def _step(self, t: int, forward: bool, gray: Callable[[int], np.ndarray]) -> np.ndarray:
        """Flow t -> t+hop (forward) or t+hop -> t, computed once per matcher and kept while
        later pairs may need it (match_in_sequence drops the steps before its i)."""
        key = (t, forward)
        if key not in self._steps:
            h = int(self.hop)
            a, b = (gray(t), gray(t + h)) if forward else (gray(t + h), gray(t))
            self._steps[key] = self._flow(a, b)
        return self._steps[key]

    @staticmethod
    def compose_two(a: tuple[np.ndarray, np.ndarray | None], b: tuple[np.ndarray, np.ndarray | None]
                    ) -> tuple[np.ndarray, np.ndarray]:
        """(flow, lost) of chain a then chain b, each (flow [h,w,2], lost [h,w] bool or None):
        a's flow plus b's flow where a lands; lost where a lands outside the image or where
        either chain was lost on the way (b's loss read where a lands)."""
        fa, la = a
        fb, lb = b
        h, w = fa.shape[:2]
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        tx, ty = gx + fa[..., 0], gy + fa[..., 1]
        lost = (tx < -0.5) | (tx >= w - 0.5) | (ty < -0.5) | (ty >= h - 0.5)
        if la is not None:
            lost |= la
        if lb is not None:
            lost |= cv2.remap(lb.astype(np.uint8), tx, ty, cv2.INTER_NEAREST,
                              borderMode=cv2.BORDER_REPLICATE) > 0
        return fa + cv2.remap(fb, tx, ty, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), lost

    @classmethod
    def _compose(cls, flows: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(flow [h,w,2] of the chain, lost [h,w] bool: the chain left the image), composed
        step after step (the reference the sliding queue's grouping is tested against)."""
        flow, lost = functools.reduce(cls.compose_two, [(f, None) for f in flows[1:]], (flows[0], None))
        return flow, np.zeros(flow.shape[:2], bool) if lost is None else lost

    def match_in_sequence(self, i: int, j: int, image: Callable[[int], np.ndarray],
                          seed: int | None = None) -> MatchResult:
        """Matches between frames i < j of one video (image: t -> [H,W,3], every frame the
        same size): with `chain` and j > i + hop the flows of the frames between (every
        hop-th) are composed (module docstring); otherwise the same as match(image(i), image(j))."""
        h = int(self.hop)
        if not self.chain or j <= i + h or (j - i) % h or image(i).shape != image(j).shape:
            return self.match(image(i), image(j), seed=seed)  # (frames of one size only)
        # pairs come in order of i: the steps and frames before i are not needed again
        for cache in (self._steps, self._grays):
            for key in [k for k in cache if (k[0] if isinstance(k, tuple) else k) < i]:
                del cache[key]

        def gray(t: int) -> np.ndarray:  # each frame converted once, shared by its two steps
            if t not in self._grays:
                self._grays[t] = to_gray(resize_max_side(to_uint8_rgb(image(t)),
                                                         self.max_side)[0])
            return self._grays[t]

        fwd, lost = self._window(True, i, j, gray)
        bwd, _ = self._window(False, i, j, gray)
        flow, cert = self._certainty(fwd, bwd, lost)
        size = image(i).shape[:2]
        return self._result(flow, cert, size, size, seed)

    def _window(self, forward: bool, i: int, j: int, gray) -> tuple[np.ndarray, np.ndarray]:
        """(flow, lost) of the chain i -> j (forward) or j -> i, from the SlidingChain of the
        direction and of i's residue modulo hop (its steps start at r, r + hop, ...; chain
        index m is the step from frame r + m hop)."""
        h = int(self.hop)
        r = i % h
        if (forward, r) not in self._chains:
            # forward: step t (t -> t+hop) comes after step t-hop; backward: step t (t+hop -> t)
            # comes after step t+hop, so the window's later steps are composed first
            combine = self.compose_two if forward else (lambda x, y: self.compose_two(y, x))
            self._chains[(forward, r)] = SlidingChain(None, combine)
        chain = self._chains[(forward, r)]
        chain.step = lambda m: (self._step(r + m * h, forward, gray), None)  # this call's frames
        return chain.window(i // h, j // h)

    def match(self, imageA: np.ndarray, imageB: np.ndarray, seed: int | None = None
              ) -> MatchResult:
        a, b = to_uint8_rgb(imageA), to_uint8_rgb(imageB)
        H, W = a.shape[:2]
        Hb, Wb = b.shape[:2]
        sa, (sx, sy) = resize_max_side(a, self.max_side)
        # B at exactly A's matching size: flow needs equal sizes; the scale back to B's
        # full resolution is then per axis.
        sb = cv2.resize(b, (sa.shape[1], sa.shape[0]), interpolation=cv2.INTER_AREA) \
            if b.shape[:2] != sa.shape[:2] else b
        flow, cert = self.flow_and_certainty(to_gray(sa), to_gray(sb))
        return self._result(flow, cert, (H, W), (Hb, Wb), seed)

    def _result(self, flow: np.ndarray, cert: np.ndarray, size_a: tuple[int, int],
                size_b: tuple[int, int], seed: int | None) -> MatchResult:
        """Sampled matches and the low-resolution warp from a flow [h,w,2] at the matching
        resolution; size_a, size_b = (H, W) of the full-resolution images."""
        rng = np.random.default_rng(self.seed if seed is None else seed)
        (H, W), (Hb, Wb) = size_a, size_b
        h, w = cert.shape
        sx, sy = w / W, h / H
        sbx, sby = w / Wb, h / Hb

        idx = sample_by_certainty(cert, self.num_matches, rng, self.sample_thresh)
        r, c = np.divmod(idx, w)
        fx, fy = flow[r, c, 0], flow[r, c, 1]
        ptsA = np.stack([(c + 0.5) / sx, (r + 0.5) / sy], axis=1)
        ptsB = np.stack([(c + fx + 0.5) / sbx, (r + fy + 0.5) / sby], axis=1)

        # Low-resolution warp: flow point-sampled at the grid cell centres (no averaging
        # across motion boundaries), certainty area-averaged over each cell.
        gh, gw = grid_shape(H, W, self.warp_side)
        centres = grid_centres(gh, gw, H, W)
        mx = (centres[..., 0] * sx - 0.5).astype(np.float32)  # COLMAP -> matching index
        my = (centres[..., 1] * sy - 0.5).astype(np.float32)
        f = cv2.remap(flow, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        warp = np.stack([(mx + f[..., 0] + 0.5) / sbx, (my + f[..., 1] + 0.5) / sby], axis=-1)
        warp_cert = cv2.resize(cert, (gw, gh), interpolation=cv2.INTER_AREA)
        return MatchResult(ptsA, ptsB, cert[r, c], warp=warp, warp_certainty=warp_cert)


class SlidingChain:
    """The composition of steps [lo, hi) of a window that slides forward, by a two-stack queue
    (the sliding-window aggregate of an associative operation): `front` holds the compositions
    of steps t..mid-1 for t = lo..mid-1 (the top is lo's), `back` the composition of steps
    mid..hi-1. Moving the window costs about three `combine` calls per step it moves, whatever
    its length; a window that moves back, or past the last one, starts afresh.

        chain = SlidingChain(step=lambda t: flow_t, combine=lambda a, b: a_then_b)
        chain.window(i, j)   # combine(step(i), ..., step(j - 1)), grouped as the queue allows
    """

    def __init__(self, step, combine):
        self.step, self.combine = step, combine
        self.lo = self.mid = self.hi = 0
        self.front: list = []
        self.back = None

    def _reset(self, at: int) -> None:
        self.lo = self.mid = self.hi = at
        self.front, self.back = [], None

    def window(self, i: int, j: int):
        if j <= i:
            raise ValueError(f"SlidingChain.window({i}, {j}): an empty window")
        if i < self.lo or j < self.hi or i >= self.hi:
            self._reset(i)
        while self.hi < j:
            x = self.step(self.hi)
            self.back = x if self.back is None else self.combine(self.back, x)
            self.hi += 1
        while self.lo < i:
            if not self.front:  # every step is in `back`: rebuild the front from i on
                self._flip(i)
                break
            self.front.pop()
            self.lo += 1
        if not self.front:
            return self.back
        return self.front[-1] if self.back is None else self.combine(self.front[-1], self.back)

    def _flip(self, start: int) -> None:
        """The front made afresh from steps start..hi-1 as suffix compositions (each step read
        once; those before `start` are dropped, so the caller may have freed them)."""
        acc = None
        for t in range(self.hi - 1, start - 1, -1):
            x = self.step(t)
            acc = x if acc is None else self.combine(x, acc)
            self.front.append(acc)
        self.lo, self.mid, self.back = start, self.hi, None
