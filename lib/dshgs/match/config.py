"""Stage 02's params, typed (defaults, one-line docs, ranges). Imports nothing heavy: the
stage module loads it for every CLI command."""
from __future__ import annotations

from dataclasses import dataclass

from ..params import param


@dataclass
class MatchConfig:
    backend: str = param("auto", "`auto`: RoMa when `romatch` imports and both weight paths are set, "
                         "else classical (`xfeat` is never picked by auto: bench/results/match.md)",
                         choices=("auto", "roma", "xfeat", "classical"))
    mode: str = param("dense", "classical backend: `dense` (DIS optical flow, FB certainty) or `sparse` (SIFT)",
                      choices=("dense", "sparse"))
    delta: object = param("auto", "Δt in frames, or `auto`: the interval whose median probe-flow motion is "
                          "`delta_target` of the longer side", lo=1, auto=True, integer=True)
    delta_target: float = param(0.03, "auto: motion per pair as a fraction of the longer side",
                                lo=0, hi=1, lo_open=True, hi_open=True)
    delta_max: int = param(5, "auto: the longest Δt (a fixed camera gets this)", lo=1)
    delta_span: float = param(0.1, "auto: a moving camera may take Δt up to this fraction of the clip "
                              "when that is longer than `delta_max` (0 = off; the 02 README, Decisions)", lo=0, hi=1)
    chain_step: float = param(0.01, "auto, dense: a Δt beyond `delta_max` is chained in hops of the frames "
                              "that move this fraction of the longer side", lo=0, hi=1, lo_open=True)
    stride: int = param(1, "a pair starts every `stride` frames", lo=1)
    num_matches: int = param(5000, "per pair: drawn by certainty (dense, roma), at most this many (sparse, xfeat)", lo=1)
    ratio: float = param(0.8, "sparse: Lowe's ratio test", lo=0, hi=1, lo_open=True)
    max_side: int = param(1024, "classical, xfeat: match on a copy downscaled to this side (0 = full size)", lo=0)
    fb_sigma: float = param(0.25, "dense: FB error (px at the matching size) where certainty = 0.61",
                            lo=0, lo_open=True)
    chain: bool = param(True, "dense: compose consecutive frames' flows for Δt > 1")
    warp_side: int = param(128, "max side of the stored low-resolution warp (dense, roma)", lo=8)
    roma_weights: str = param("", "roma_outdoor.pth; empty = not configured (never downloaded)")
    dinov2_weights: str = param("", "dinov2_vitl14_pretrain.pth; empty = not configured")
    roma_coarse_res: int = param(560, "RoMa's coarse working resolution (a multiple of 14)", lo=14)
    roma_upsample_res: int = param(864, "RoMa's upsampling resolution", lo=14)
    xfeat_method: str = param("lighterglue", "xfeat: `lighterglue` (XFeat + LighterGlue), `sparse` (mutual NN) "
                              "or `star` (XFeat*, semi-dense)", choices=("lighterglue", "sparse", "star"))
    xfeat_top_k: int = param(4096, "xfeat: keypoints per frame", lo=1)
    seed: int = param(0, "sampling seed; pair (i, j) uses seed + i")

    def matcher_conf(self, name: str, device: str) -> dict:
        """The conf of matcher backend `name` (a key of match.BACKENDS)."""
        if name == "sift":
            return {"max_side": self.max_side, "ratio": self.ratio, "num_matches": self.num_matches}
        if name == "dense":
            return {"max_side": self.max_side, "num_matches": self.num_matches, "fb_sigma": self.fb_sigma,
                    "warp_side": self.warp_side, "seed": self.seed, "chain": bool(self.chain)}
        if name == "xfeat":
            return {"method": self.xfeat_method, "max_side": self.max_side, "top_k": self.xfeat_top_k,
                    "num_matches": self.num_matches, "device": device}
        return {"roma_weights": self.roma_weights, "dinov2_weights": self.dinov2_weights,
                "num_matches": self.num_matches, "coarse_res": self.roma_coarse_res,
                "upsample_res": self.roma_upsample_res, "warp_side": self.warp_side,
                "device": device, "seed": self.seed}
