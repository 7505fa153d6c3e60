"""Stage 03's params, typed (defaults, one-line docs, ranges, the rule across them): the one
place they are written. The stage's PARAMS, its param check and the README table derive
from `ClassifyConfig`, which the library reads. Imports nothing heavy: the stage module
loads it for every CLI command."""
from __future__ import annotations

from dataclasses import dataclass

from ...errors import DshgsError
from ...params import param


@dataclass
class ClassifyConfig:
    criterion: str = param("ratio", "an instance is dynamic when its consistent-match `ratio` is under "
                           "`tau_ratio`, its `density` (relative to the frame's) under `tau_density`, or `both`",
                           choices=("density", "ratio", "both"))
    tau_density: float = param(0.3, "on density_rel (1.0 = as dense as the frame's average)",
                               lo=0, hi=1, lo_open=True, hi_open=True)
    tau_ratio: float = param(0.5, "consistent / all matches inside the mask", lo=0, hi=1, lo_open=True, hi_open=True)
    threshold_px: float = param(1.5, "inlier threshold of every geometric model (the most), pixels of a frame "
                                "whose longer side is `threshold_side`", lo=0, lo_open=True)
    threshold_side: int = param(854, "the longer side `threshold_px` is for (DAVIS 480p); scaled with the "
                                "frames' longer side (0 = never scale)", lo=0)
    adaptive_k: float = param(3.0, "final threshold = k x the inlier noise, in [min_threshold_px, "
                              "threshold_px] (0 = keep threshold_px)", lo=0)
    min_threshold_px: float = param(0.3, "the adaptive threshold's floor", lo=0)
    motion_bins: int = param(1, "epipolar pairs: the adaptive threshold per quantile bin of the matches' image "
                             "motion, each from its own inliers, never under the pair's (a dense matcher errs more "
                             "where the image moves more; 04's verify_motion_bins; 1 = one threshold per pair, the "
                             "default: a fast mover fills the top bin and widens it, README)", lo=1)
    method: str = param("magsac", "robust estimator", choices=("magsac", "ransac"))
    unknown_K: str = param("self", "`self`: E with a self-calibrated focal, else the guess; `guess`: E with "
                           "focal = 1.2 x max side; `fundamental`", choices=("self", "guess", "fundamental"))
    aperture_frac: float = param(0.0, "matches judged across the image structure only (the aperture "
                                 "problem: a dense match on a stripe or an edge may slide along it): each "
                                 "residual weighted by the structure tensor over a Gaussian of this fraction of "
                                 "the longer side, as 04's verify_aperture_frac (0 = isotropic, the default: "
                                 "0.006 also discounts a small mover's evidence, README)", lo=0)
    min_certainty: float = param(0.5, "matches under this certainty (02's) are not used", lo=0, hi=1, hi_open=True)
    min_matches: int = param(30, "a pair with fewer matches is unusable", lo=1)
    homography_explains: float = param(0.6, "degenerate when H accepts at least this fraction of E's inliers",
                                       lo=0, hi=1, lo_open=True, hi_open=True)
    parallax_quantile: float = param(0.0, "homography pairs: threshold >= parallax_factor x this quantile of "
                                     "all residuals (static parallax; 0 = off)", lo=0, hi=1)
    parallax_factor: float = param(1.5, "see parallax_quantile", lo=0)
    min_instance_matches: int = param(8, "pooled matches an instance needs for its ratio to count", lo=0)
    min_evidence_pairs: int = param(1, "an instance (or its fine candidates) is dynamic only when its "
                                    "inconsistent matches come from at least this many pairs whose frame "
                                    "intervals do not overlap: a matcher's failure spreads over many matches "
                                    "of one flow (and every chained pair through it), one piece of evidence, "
                                    "not many (1 = any, the default: README)", lo=1)
    ratio_quantile: float = param(1.0, "an instance's ratio pools its lowest-ratio pairs holding this fraction "
                                  "of its matches (1 = all)", lo=0, hi=1, lo_open=True)
    ratio_z: float = param(0.0, "ratio test on the Wilson upper bound at z sigmas (0 = off)", lo=0)
    sides: str = param("both", "`A`: x_A in frame i only (the paper's); `both`: also x_B in frame j",
                       choices=("A", "both"))
    candidates: str = param("union", "`instances`: one verdict per stage-01 instance over its track; `fine`: "
                            "superpixels inside each instance judged by their own matches, shrunk towards the "
                            "instance's ratio over a window (fine.py); `union`: both",
                            choices=("instances", "fine", "union"))
    union_static_ratio: float = param(0.85, "union: superpixels whose own matches (>= 5) are at least this "
                                      "consistent stay static (> 1 = off)", lo=0, lo_open=True)
    superpixel_px: int = param(16, "fine: SLIC superpixel side (pixels of the id maps)", lo=0, lo_open=True)
    window: int = param(4, "fine: frames either side pooled into an instance's ratio", lo=0)
    shrink: float = param(10.0, "fine: weight (in matches) of the instance-ratio prior", lo=0)
    fine_gate: float = param(0.9, "fine: only instances whose windowed ratio is under this", lo=0, hi=1, lo_open=True)
    propagate: bool = param(True, "carry dynamic labels along the matches into the frames where an instance "
                            "looked static (propagate.py)")
    refine: str = param("grabcut", "`grabcut`: redraw each frame's mask along colour edges inside a band "
                        "(grabcut.py); `none`: the instances' own edges", choices=("grabcut", "none"))
    refine_sure_px: int = param(14, "grabcut: the mask eroded by this stays dynamic (px at a longer side of "
                                "threshold_side, scaled like threshold_px)", lo=0)
    refine_band_px: int = param(18, "grabcut: pixels farther than this from the mask stay static", lo=0)
    bias: str = param("lowtex", "the semantic bias set (never dynamic): `lowtex` (textureless regions such as "
                      "sky and road), `onnx` (a segmentation model), `none`", choices=("lowtex", "onnx", "none"))
    bias_model: str = param("", "ONNX model path when bias=onnx")
    bias_labels: list = param(["sky", "road"], "the bias set's labels (bias=onnx)")
    bias_veto: bool = param(True, "the bias set is never dynamic, whatever the criterion")
    bias_hit_frac: float = param(0.7, "an instance is in the bias set when this fraction of it is ...", lo=0, hi=1)
    bias_quantile: float = param(0.5, "... in this quantile of the sampled frames where it is seen "
                                 "(0.5 = the median frame)", lo=0, hi=1)
    bias_stride: int = param(5, "compute the bias every N frames (it changes slowly)", lo=1)
    hole_px: int = param(64, "cleanup: fill holes smaller than this (frame pixels)", lo=0)
    speck_px: int = param(64, "cleanup: drop blobs smaller than this", lo=0)
    sliver_px: int = param(1, "cleanup: drop parts thinner than 2 x sliver_px + 1", lo=0)
    dilate_px: int = param(0, "grow the final masks by this radius", lo=0)

    @staticmethod
    def check_rules(p: dict) -> None:
        """The rule across params (`p`: every param, defaults filled in); DshgsError naming them."""
        if float(p["min_threshold_px"]) > float(p["threshold_px"]):
            raise DshgsError(f"03_classify params: min_threshold_px={p['min_threshold_px']} exceeds "
                             f"threshold_px={p['threshold_px']}; lower it or raise threshold_px")
