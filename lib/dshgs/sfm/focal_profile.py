"""How well a clip determines its focal length: bundle adjustment's cost profiled over it.

A guessed K is refined by bundle adjustment, which always returns *a* focal. Whether that
focal means anything depends on the camera's motion: under a constant rotation (a car driving
straight, a dolly that does not turn) the scaling of every world point's lateral offset by
1/k, about any axis through the camera centres' rotation frame, together with a focal of k f
reproduces every observation exactly (x = f X/Z = (k f)(X/k)/Z), so no image says which k is
right. The focal is fixed only by rotation (and, weakly, by lens distortion). Measured here:
the synth street (no turn) returned -21 % and +116 % focal errors with the poses right to
0.03 deg, so the poses cannot tell a wrong focal either.

Method (the profile likelihood of the focal): starting from the adjusted model, bundle
adjustment with the focal held at f* x s for steps s on either side (points, poses and
distortion free; each step warm-started from its neighbour nearer f*), the sum of squared
reprojection errors SSE(s), and
    delta_chi2(s) = (SSE(s) - SSE(1)) / sigma^2,  sigma^2 = SSE(1) / (2 n_obs - n_params),
the chi-square increase in units of the observations' own noise. A parabola in log s gives
the 1-sigma relative uncertainty of the focal, 1 / sqrt(curvature). Over REL_SIGMA_MAX the
clip does not determine the focal (04 then holds K at the guess and says so).
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import pycolmap

from .colmap_model import observation_errors, solve_bundle_adjustment

# multiplicative steps of the focal on either side of the adjusted one: +-8 % is well inside
# a lens's basin (the model stays the same model), +-16 % shows whether the curve is a parabola
STEPS = (0.86, 0.93, 1.075, 1.16)
# above this 1-sigma relative uncertainty the focal is not determined: a lens known to
# +-10 % moves a 480-px frame's corner by over 20 px at the edge of a wide view
REL_SIGMA_MAX = 0.10
PROFILE_MAX_ITERATIONS = 50
MIN_POINTS = 20  # fewer points seen twice: nothing to profile (the focal is not determined)


@dataclass
class FocalProfile:
    """focal_px: the adjusted focal; rel_sigma: its 1-sigma relative uncertainty (inf: the
    cost does not rise); determined: rel_sigma <= REL_SIGMA_MAX; rows: per step
    {"scale", "focal_px", "sse", "delta_chi2"}; noise_px: the observations' rms error;
    model: the model adjusted with its focal free (the profile's centre)."""

    focal_px: float
    rel_sigma: float
    determined: bool
    noise_px: float
    rows: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    model: pycolmap.Reconstruction | None = field(default=None, repr=False)

    def summary(self) -> dict:
        return {"focal_px": round(self.focal_px, 3),
                "rel_sigma": None if not math.isfinite(self.rel_sigma) else round(self.rel_sigma, 5),
                "determined": self.determined, "rel_sigma_max": REL_SIGMA_MAX,
                "noise_px": round(self.noise_px, 4), "profile": self.rows,
                "profile_s": round(self.seconds, 2)}

    def describe(self) -> str:
        if not math.isfinite(self.rel_sigma):
            return "the reprojection error does not rise as the focal changes"
        return f"focal {self.focal_px:.1f} px +- {100 * self.rel_sigma:.1f} % (1 sigma)"


def _focal(cam: pycolmap.Camera) -> float:
    return float(np.mean([cam.params[i] for i in cam.focal_length_idxs()]))


def _sse(rec: pycolmap.Reconstruction) -> tuple[float, int]:
    errs = [e for e in observation_errors(rec).values() if e.size]
    e = np.concatenate(errs) if errs else np.zeros(0)
    return float(np.sum(e.astype(np.float64) ** 2)), int(e.size)


def _adjust_with_focal(rec: pycolmap.Reconstruction, focal: float | None, num_threads: int) -> None:
    """Bundle adjustment of `rec` in place, its (one shared) camera's focal held at `focal`
    (None: refined with the rest)."""
    cam = next(iter(rec.cameras.values()))
    if focal is not None:
        params = np.array(cam.params, np.float64)
        params[list(cam.focal_length_idxs())] = focal
        cam.params = params
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = focal is None
    opts.refine_extra_params = bool(len(cam.extra_params_idxs()))
    opts.refine_principal_point = False
    opts.print_summary = False
    so = opts.ceres.solver_options
    so.max_num_iterations = PROFILE_MAX_ITERATIONS
    so.function_tolerance = 1e-7  # delta chi2 needs a few digits of a cost of thousands
    so.num_threads = num_threads
    solve_bundle_adjustment(rec, opts)


def profile_focal(rec: pycolmap.Reconstruction, steps=STEPS, num_threads: int = 1,
                  log: logging.Logger | None = None) -> FocalProfile:
    """The focal profile of model `rec` (one shared camera; `rec` is not changed). The model
    is first adjusted with its focal free (frames registered after mapping carry only their
    PnP poses, so the mapper's model is not yet at the cost's minimum); that model is the
    profile's `model`."""
    t0 = time.perf_counter()
    rec = pycolmap.Reconstruction(rec)
    # a point seen once constrains nothing (and Ceres' bundle adjuster refuses it)
    for pid in [pid for pid, pt in rec.points3D.items() if pt.track.length() < 2]:
        rec.delete_point3D(pid)
    cam = next(iter(rec.cameras.values()))
    if rec.num_points3D() < MIN_POINTS:
        return FocalProfile(_focal(cam), math.inf, False, 0.0, [], time.perf_counter() - t0, rec)
    _adjust_with_focal(rec, None, num_threads)
    f0 = _focal(cam)
    sse0, n_obs = _sse(rec)
    n_reg = sum(1 for im in rec.images.values() if im.has_pose)
    n_params = 3 * rec.num_points3D() + 6 * n_reg + len(cam.params)
    dof = max(2 * n_obs - n_params, 1)
    sigma2 = max(sse0 / dof, 1e-12)
    rows = [{"scale": 1.0, "focal_px": round(f0, 3), "sse": round(sse0, 4), "delta_chi2": 0.0}]
    # outward from f*: each step warm-started from the previous one on its side
    for side in (sorted(s for s in steps if s < 1)[::-1], sorted(s for s in steps if s > 1)):
        work = pycolmap.Reconstruction(rec)
        for s in side:
            _adjust_with_focal(work, f0 * s, num_threads)
            sse, _ = _sse(work)
            rows.append({"scale": s, "focal_px": round(f0 * s, 3), "sse": round(sse, 4),
                         "delta_chi2": round((sse - sse0) / sigma2, 3)})
    rows.sort(key=lambda r: r["scale"])
    x = np.log([r["scale"] for r in rows])
    y = np.array([r["delta_chi2"] for r in rows])
    curvature = float(np.polyfit(x, y, 2)[0])
    rel_sigma = 1.0 / math.sqrt(curvature) if curvature > 0 else math.inf
    prof = FocalProfile(f0, rel_sigma, rel_sigma <= REL_SIGMA_MAX, math.sqrt(sse0 / max(n_obs, 1)),
                        rows, time.perf_counter() - t0, rec)
    if log:
        log.info("04_sfm: focal profile: %s; delta chi2 %s at x %s (%.1f s)", prof.describe(),
                 " / ".join(f"{r['delta_chi2']:.3g}" for r in rows),
                 " / ".join(f"{r['scale']:.3g}" for r in rows), prof.seconds)
    return prof


def judge_focal(result, cfg, log: logging.Logger, focal_guess: float | None) -> dict | None:
    """Stage 04 on its final model: when the focal was a guess refined by bundle adjustment,
    its profile; a clip that does not determine it gets K held at `focal_guess` (the focal
    the mapping started from), one more adjustment at that focal, and one warning line
    naming source.focal. Writes registration["camera"]["focal"]; returns that (None: the
    focal was given or already held)."""
    from .reconstruction import sync_with_model

    cam_info = result.registration.get("camera", {})
    if cam_info.get("K_source") == "source" or not cam_info.get("refined") or not cfg.focal_check:
        return None
    if result.mode not in ("incremental", "global"):
        return None  # a fixed / rotating camera: rotation_ba decides the focal
    threads = max(1, int(cfg.num_threads or 1))
    rec = result.reconstruction
    prof = profile_focal(rec, num_threads=threads, log=log)
    info = {"source": "estimated" if prof.determined else "guessed", **prof.summary()}
    cam = next(iter(rec.cameras.values()))
    side = float(max(cam.width, cam.height))
    # the model adjusted as a whole (the profile's centre): frames registered after mapping
    # are refined with the rest
    result.reconstruction = rec = prof.model
    if not prof.determined and focal_guess:
        _adjust_with_focal(rec, float(focal_guess), threads)
        info["held_at_px"] = round(float(focal_guess), 3)
        cam_info["refined"] = False
        msg = (f"the clip does not determine the focal length ({prof.describe()}: the camera hardly "
               f"turns); K held at the guess {focal_guess:.0f} px ({focal_guess / side:.2f} x the longer "
               "side); give the lens with --set source.focal=F (F x the longer side, e.g. 0.6 for a "
               "wide phone or dashcam lens) when it is known")
        log.warning("04_sfm: %s", msg)
        result.registration.setdefault("warnings", []).append(msg)
    elif prof.determined:
        log.info("04_sfm: focal estimated: %s (%.2f x the longer side)", prof.describe(),
                 prof.focal_px / side)
    sync_with_model(result)
    cam_info["focal"] = info
    return info

