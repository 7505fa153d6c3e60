"""Stage 03's params: defaults and checks. Imports nothing heavy (the stage module loads it
when every CLI command starts)."""
from __future__ import annotations

from ..errors import DshgsError

DEFAULTS: dict = {
    "criterion": "ratio",        # density | ratio | both
    "tau_density": 0.3,          # on density_rel (1.0 = as dense as the frame's average)
    "tau_ratio": 0.5,            # consistent / all matches inside the mask
    "threshold_px": 1.5,         # inlier threshold of every geometric model (max), pixels of a
    "threshold_side": 854,       #   frame whose longer side is threshold_side (DAVIS 480p);
                                 #   scaled with the frames' longer side (0 = never scale)
    "adaptive_k": 3.0,           # final threshold = k x inlier noise, in [min_threshold_px,
    "min_threshold_px": 0.3,     #   threshold_px]; 0 = keep threshold_px
    "method": "magsac",          # magsac | ransac
    "unknown_K": "self",         # self (E with a self-calibrated focal, else the guess) |
                                 # guess (E with focal = 1.2 x max side) | fundamental
    "min_certainty": 0.5,        # matches under this certainty (02's) are not used
    "min_matches": 30,           # a pair with fewer matches is unusable
    "homography_explains": 0.6,  # degenerate when H accepts >= this fraction of E's inliers
    "parallax_quantile": 0.0,    # homography pairs: threshold >= parallax_factor x this
    "parallax_factor": 1.5,      #   quantile of all residuals (static parallax; 0 = off)
    "min_instance_matches": 8,   # pooled matches an instance needs for its ratio to count
    "ratio_quantile": 1.0,       # an instance's ratio pools its lowest-ratio pairs holding
                                 #   this fraction of its matches (1 = all; density.low_ratio)
    "ratio_z": 0.0,              # ratio test on the Wilson upper bound at z sigmas (0 = off)
    "sides": "both",             # A (x_A in frame i only, the paper's) | both (also x_B in j)
    # candidates: "instances" = one verdict per stage-01 instance over its whole track;
    # "fine" = per frame, superpixels inside each instance, each judged by its own matches
    # shrunk towards its instance's ratio over a window of frames (see fine.py)
    "candidates": "union",
    "union_static_ratio": 0.85,  # union: superpixels whose own matches (>= 5) are at least
                                 #   this consistent stay static (> 1 = off)
    "superpixel_px": 16,         # fine: SLIC superpixel side (pixels of the id maps)
    "window": 4,                 # fine: frames either side pooled into an instance's ratio
    "shrink": 10.0,              # fine: weight (in matches) of the instance ratio prior
    "fine_gate": 0.9,            # fine: only instances whose windowed ratio is under this
    "propagate": True,           # carry dynamic labels along the matches into the frames
                                 #   where an instance looked static (propagate.py)
    "refine": "grabcut",         # grabcut: redraw each frame's mask along colour edges inside
                                 #   a band (refine.py) | none: the instances' own edges
    "refine_sure_px": 14,        # grabcut: the mask eroded by this stays dynamic, and
    "refine_band_px": 18,        #   pixels farther than this stay static (px at a longer
                                 #   side of threshold_side, scaled like threshold_px)
    "bias": "lowtex",            # lowtex | onnx | none
    "bias_model": "",            # ONNX model path when bias=onnx
    "bias_labels": ["sky", "road"],
    "bias_veto": True,           # the bias set is never dynamic, whatever the criterion
    "bias_hit_frac": 0.7,        # an instance is in the bias set when this fraction of it is
    "bias_quantile": 0.5,        #   ... in this quantile of the sampled frames where it is seen
    "bias_stride": 5,            # compute the bias every N frames (it changes slowly)
    "hole_px": 64,               # cleanup: fill holes smaller than this (frame pixels)
    "speck_px": 64,              # cleanup: drop blobs smaller than this
    "sliver_px": 1,              # cleanup: drop parts thinner than 2 * sliver_px + 1
    "dilate_px": 0,              # grow the final masks by this radius
}

_CHOICES = {"criterion": ("density", "ratio", "both"), "sides": ("A", "both"),
            "unknown_K": ("self", "guess", "fundamental"), "method": ("magsac", "ransac"),
            "candidates": ("instances", "fine", "union"), "bias": ("lowtex", "onnx", "none"),
            "refine": ("grabcut", "none")}


def check_params(params: dict) -> None:
    """Ranges and choices of stage 03's params; DshgsError naming the param and the fix.
    Keys missing from `params` are not checked (defaults are valid)."""
    p = params
    for k, choices in _CHOICES.items():
        if k in p and p[k] not in choices:
            raise DshgsError(f"03_classify param {k}={p[k]!r}: use one of {', '.join(choices)}")
    if "min_certainty" in p and not 0.0 <= float(p["min_certainty"]) < 1.0:
        raise DshgsError(f"03_classify param min_certainty={p['min_certainty']!r} must be in "
                         "[0, 1) (0 = use every match)")
    if "ratio_quantile" in p and not 0.0 < float(p["ratio_quantile"]) <= 1.0:
        raise DshgsError(f"03_classify param ratio_quantile={p['ratio_quantile']!r} must be in "
                         "(0, 1] (1 = pool every pair)")
    if "union_static_ratio" in p and not float(p["union_static_ratio"]) > 0.0:
        raise DshgsError(f"03_classify param union_static_ratio={p['union_static_ratio']!r} must "
                         "be > 0 (above 1 = off)")
    if "bias_quantile" in p and not 0.0 <= float(p["bias_quantile"]) <= 1.0:
        raise DshgsError(f"03_classify param bias_quantile={p['bias_quantile']!r} must be in "
                         "[0, 1] (0.5 = the median frame)")
    if "fine_gate" in p and not 0.0 < float(p["fine_gate"]) <= 1.0:
        raise DshgsError(f"03_classify param fine_gate={p['fine_gate']!r} must be in (0, 1]")
    for k in ("tau_density", "tau_ratio", "homography_explains"):
        if k in p and not (isinstance(p[k], (int, float)) and 0.0 < float(p[k]) < 1.0):
            raise DshgsError(f"03_classify param {k}={p[k]!r} is out of range: it must be a "
                             f"number in (0, 1) (e.g. --set 03_classify.{k}=0.5)")
    for k in ("threshold_px", "superpixel_px"):
        if k in p and not float(p[k]) > 0:
            raise DshgsError(f"03_classify param {k}={p[k]!r} must be > 0")
    for k in ("adaptive_k", "min_threshold_px", "ratio_z", "shrink", "window", "hole_px",
              "speck_px", "sliver_px", "dilate_px", "min_instance_matches", "threshold_side",
              "refine_sure_px", "refine_band_px"):
        if k in p and float(p[k]) < 0:
            raise DshgsError(f"03_classify param {k}={p[k]!r} must be >= 0")
    if "threshold_px" in p and "min_threshold_px" in p and \
            float(p["min_threshold_px"]) > float(p["threshold_px"]):
        raise DshgsError(f"03_classify params: min_threshold_px={p['min_threshold_px']} exceeds "
                         f"threshold_px={p['threshold_px']}; lower it or raise threshold_px")
    for k in ("min_matches", "bias_stride"):
        if k in p and int(p[k]) < 1:
            raise DshgsError(f"03_classify param {k}={p[k]!r} must be >= 1")


def resolve_params(params: dict | None) -> dict:
    """Defaults overlaid with `params` (unknown keys are errors), checked."""
    p = dict(DEFAULTS)
    for k, v in (params or {}).items():
        if k not in DEFAULTS:
            raise DshgsError(f"03_classify: unknown param {k!r}; known: {sorted(DEFAULTS)}")
        p[k] = v
    check_params(p)
    return p
