"""Stage 04's rigidity fit: every region the verification finally calls dynamic, fitted as one
rigid body (motion/rigidity.py), written as `rigid.json` (docs/formats.md, 04_sfm).

    ids = finally_dynamic(rows)                       # verify.json's regions -> instance ids
    content = rigid_objects(tracks, ids, world_to_camera, K, ground, seed=0, log=log)
    write_rigid(out / "rigid.json", content)

"Finally dynamic" is what the final masks hold at the instance level: a region verified
dynamic, or one the verification left undecided that stage 03 called dynamic (its first
pass stands). The inputs are the verification's own: its chained tracks (one stage-01
instance per track), the kept model's registered poses, and the ground plane of that
model's points under its cameras (contact.ground_under_cameras, the plane the contact test
fits). Pixels are undistorted to the pinhole K of the model's camera first (pinhole_tracks):
the object fit projects with K alone. Observations in frames the model did not register are
dropped (no camera to measure them against). The yardstick is the static tracks' noise
(rigidity.static_noise) over every track outside the dynamic regions, measured once.

Poses and points are in the model frame (04's cameras.json / sparse/, not normalised), the
points in the object's own coordinates (rigidity's frame: world axes, origin at the
points' centroid in the first fitted frame). A rigid object's pose is given for every frame
from its first fitted frame to its last (rigidity interpolates between fits: SLERP, linear
centre) and null outside: what the object did where it was not seen is not known.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from ... import io
from ..rigidity import RigidResult, fit_rigid, static_noise
from .tracks import Tracks

FORMAT = 1
MAX_POINTS = 4000  # object points written per rigid object (a seeded subsample beyond)


def finally_dynamic(rows: list[dict]) -> list[int]:
    """The instance ids (ascending) of verify.json's `regions` that are dynamic in the final
    masks at the instance level: verified dynamic, or undecided with 03's first pass dynamic
    (refine.verify_masks keeps 03's verdict there)."""
    return sorted(int(r["id"]) for r in rows if r.get("verdict") == "dynamic" or (
        r.get("verdict") == "undecided" and float(r.get("first_pass_dynamic_frac") or 0) >= 0.5))


def pinhole_tracks(tracks: Tracks, camera) -> tuple[Tracks, np.ndarray]:
    """(tracks in undistorted pixels, K [3,3]) for a pycolmap Camera: every observation through
    the camera's own model to normalised coordinates and back through its pinhole K."""
    K = np.asarray(camera.calibration_matrix(), np.float64)
    v = tracks.frame >= 0
    xy = np.full(tracks.xy.shape, np.nan)
    if v.any():
        n = np.asarray(camera.cam_from_img(tracks.xy[v].reshape(-1, 2)), np.float64)
        xy[v] = n * [K[0, 0], K[1, 1]] + K[:2, 2]
    return Tracks(xy, tracks.frame.copy(), tracks.region.copy()), K


def _num(x) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), 6)


def object_json(res: RigidResult, n_frames: int, seed: int = 0) -> dict:
    """One `objects` entry of rigid.json from a fit_rigid result (format in the module docstring)."""
    poses = points = None
    if res.verdict == "rigid" and res.object_to_world is not None:
        lo, hi = min(res.fitted_frames), max(res.fitted_frames)
        poses = [np.round(res.object_to_world[f], 7).tolist() if lo <= f <= hi else None
                 for f in range(n_frames)]
        X = res.points if res.points is not None else np.zeros((0, 3))
        if len(X) > MAX_POINTS:
            X = X[np.sort(np.random.default_rng(seed).choice(len(X), MAX_POINTS, replace=False))]
        points = np.round(X, 6).tolist()
    return {"object_id": int(res.object_id), "verdict": res.verdict, "why": res.why, "model": res.model,
            "residual_px": _num(res.residual_px), "ratio": _num(res.ratio), "tracks": int(res.tracks),
            "scale": _num(res.scale), "frames": [int(f) for f in res.fitted_frames],
            "object_to_world": poses, "points": points}


def empty(n_frames: int) -> dict:
    """The rigid.json content with no objects (the fit off, skipped, or nothing dynamic)."""
    return {"format": FORMAT, "frame": "model", "n_frames": int(n_frames), "noise_px": None, "ground": None,
            "seconds": 0.0, "objects": []}


def write_rigid(path: Path, content: dict) -> None:
    """rigid.json (read back by artifacts.read_rigid)."""
    io.write_json(path, io.json_safe(content))


def rigid_objects(tracks: Tracks, dynamic_ids, world_to_camera: list, K: np.ndarray,
                  ground: tuple[np.ndarray, float] | None, *, seed: int = 0,
                  log: logging.Logger | None = None) -> dict:
    """The rigid.json content. tracks: chained tracks in pinhole pixels (pinhole_tracks);
    dynamic_ids: the instance ids to fit (finally_dynamic); world_to_camera: one [4,4] or
    None (not registered) per frame of the clip; K [3,3]; ground (normal [3], offset) of
    the plane n.X + offset = 0 in the same frame, or None (then no object gets a scale:
    fit_rigid leaves a rigid one undecided)."""
    log = log or logging.getLogger("dshgs.sfm")
    t0 = time.perf_counter()
    F = len(world_to_camera)
    out = empty(F)
    if ground is not None:
        out["ground"] = {"normal": [round(float(v), 7) for v in ground[0]],
                         "offset": round(float(ground[1]), 7)}
    ids = sorted({int(i) for i in dynamic_ids})
    if not ids or len(tracks) == 0:
        return out
    reg = np.array([T is not None for T in world_to_camera], bool)
    T = np.stack([np.eye(4) if Tf is None else np.asarray(Tf, np.float64) for Tf in world_to_camera])
    # observations in unregistered frames: no camera to triangulate or place them with
    frame = np.where((tracks.frame >= 0) & reg[np.clip(tracks.frame, 0, F - 1)], tracks.frame, -1)
    xy = np.where((frame >= 0)[..., None], tracks.xy, np.nan)
    static = ~np.isin(tracks.region, ids)
    noise = static_noise(xy[static], frame[static], T, K, seed=seed)
    out["noise_px"] = _num(noise)
    for oid in ids:
        sel = (tracks.region == oid) & ((frame >= 0).sum(1) >= 2)
        t1 = time.perf_counter()
        res = fit_rigid(oid, xy[sel], frame[sel], K, T, ground, noise, seed=seed)
        out["objects"].append(object_json(res, F, seed))
        log.info("04_sfm rigid: object %d %s (%d tracks, %.1fs): %s", oid, res.verdict, res.tracks,
                 time.perf_counter() - t1, res.why)
    out["seconds"] = round(time.perf_counter() - t0, 3)
    log.info("04_sfm rigid: %d objects fitted, %d rigid (%.1fs)", len(ids),
             sum(o["verdict"] == "rigid" for o in out["objects"]), out["seconds"])
    return out
