"""Is a moving object rigid? One SE(3) per frame fitted to its tracks, judged against the
noise of the static tracks of the same clip, and put in the world at the scale where it
rests on the ground.

    noise = static_noise(static_xy, static_frame, world_to_camera, K)
    res = fit_rigid(object_id, xy, frame, K, world_to_camera, ground, noise)
    res.verdict ("rigid" | "non-rigid" | "undecided"), res.object_to_world [F,4,4], res.points

The pose fit (object_sfm.py) treats the object as its own scene and bundle-adjusts one
pose per frame and one point per track. The test compares like with like: the median
reprojection residual of the object's tracks under that one rigid model against the
median residual of the static tracks triangulated under the registered cameras (the
matcher's and the chaining's noise on this clip), both over tracks of object_sfm's
MIN_JUDGED_LENGTH or more observations. A rigid object's tracks fit its model as well as
the static ones fit theirs; a deforming or articulated one's fit worse by its deformation.
Rigid when the ratio is at most `max_noise_ratio` (2: a moving object's matches may be
blurred, twice as noisy as the static ones); the static median is floored at
`noise_floor_px` (0.05 px: below any matcher's accuracy; it keeps the ratio of exact,
synthetic matches defined). Pairwise Sampson distances of each pair's matches under the
fitted motion were tried first and did not separate: between two neighbouring frames a
slow deformation is nearly a rigid motion (a pulsing box, exact matches: median 0.066 px,
1.3 x the floor, judged rigid).

Scale (monocular: a moving object's size and distance trade off exactly, every scale is
an equally rigid motion). It is fixed by the ground contact: the object rests on the
ground, so its lowest triangulated point is at height 0 in every frame. At scale s a point
seen at unit-scale camera coordinates Y in frame f has height h = hc_f + s n.(R_f^T Y)
(hc_f the camera's height over the plane n.X + d = 0 of motion/multiview/contact.py), so
s_f = hc_f / max_points(-n.(R_f^T Y)); the median over frames is the scale. A lowest point
at height e above the true contact makes s too large by hc / (hc - e): the object's
lowest observed point should be near its base (a box's, a car's sill). Without a ground
plane the object stays `undecided` (4D): no scale is guessed.

With the ground known, the fit is also re-done as a planar motion on it (planar_motion.py:
3 dof per frame, what cars, carts and sliding boxes do), from each 6-dof start. The planar
model is kept unless the Bayesian information criterion over the same observations, sigma
the static noise (median |r| / 1.177, 2D Gaussian), prefers the 6-dof one; the verdict then
judges the kept model's residual against the same yardstick. Synth rigidbox cart, 0.1 px
jitter: translation 1.37 -> 0.58 % of the path at its worst frame (bench/results/rigid.md).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .object_sfm import ObjectFit, object_poses, observations, reprojection_residuals
from .planar_motion import planar_poses

VERDICTS = ("rigid", "non-rigid", "undecided")


@dataclass
class RigidResult:
    object_id: int
    verdict: str
    why: str
    residual_px: float | None = None        # the object's median reprojection residual (rigid fit)
    noise_px: float | None = None           # the static tracks' median (known cameras)
    ratio: float | None = None
    scale: float | None = None              # object units -> world units (ground contact)
    fitted_frames: list[int] = field(default_factory=list)
    object_to_world: np.ndarray | None = None   # [F,4,4], every frame (interpolated between fits)
    points: np.ndarray | None = None        # [M,3] object-frame points (world units)
    tracks: int = 0
    model: str | None = None                # "planar" (on the ground) | "6-dof": the one judged
    bic: dict | None = None                 # {"planar", "6-dof"}: the models compared (ground known)

    def to_json(self) -> dict:
        r = lambda x: None if x is None or not np.isfinite(x) else round(float(x), 6)  # noqa: E731
        return {"object_id": int(self.object_id), "verdict": self.verdict, "why": self.why,
                "residual_px": r(self.residual_px), "noise_px": r(self.noise_px), "ratio": r(self.ratio),
                "scale": r(self.scale), "model": self.model,
                "bic": None if self.bic is None else {k: r(v) for k, v in self.bic.items()}, "tracks": int(self.tracks), "fitted_frames": list(map(int, self.fitted_frames)),
                "object_to_world": None if self.object_to_world is None else
                np.round(self.object_to_world, 7).tolist()}


def static_noise(xy: np.ndarray, frame: np.ndarray, world_to_camera: np.ndarray, K: np.ndarray,
                 max_tracks: int = 2000, seed: int = 0) -> float | None:
    """Median reprojection residual (px) of static tracks xy [N,L,2] / frame [N,L] (NaN / -1
    after their end) triangulated under the registered cameras world_to_camera [F,4,4]: the
    noise of this clip's matches and chaining, the yardstick of a rigid fit."""
    keep = np.flatnonzero((frame >= 0).sum(1) >= 2)
    if len(keep) > max_tracks:
        keep = np.sort(np.random.default_rng(seed).choice(keep, max_tracks, replace=False))
    r = reprojection_residuals(xy[keep], frame[keep], world_to_camera, K)
    return float(np.median(r)) if len(r) else None


def ground_scale(fit: ObjectFit, world_to_camera: np.ndarray, normal: np.ndarray,
                 offset: float) -> float | None:
    """The scale at which the object's lowest triangulated point touches the ground plane
    normal . X + offset = 0 (module docstring); None when no frame gives a positive one."""
    X = fit.points[np.isfinite(fit.points[:, 0])]
    if len(X) == 0:
        return None
    s = []
    for f, T in fit.poses.items():
        Y = X @ T[:3, :3].T + T[:3, 3]
        Rc, tc = world_to_camera[f][:3, :3], world_to_camera[f][:3, 3]
        centre = -Rc.T @ tc
        hc = float(normal @ centre + offset)
        down = float(np.max(-(Y @ Rc) @ normal))  # rows Y @ Rc = (R_c^T Y)^T
        if hc > 0 and down > 0:
            s.append(hc / down)
    return float(np.median(s)) if s else None


def _world_track(P: dict[int, np.ndarray], X: np.ndarray, n_frames: int
                 ) -> tuple[np.ndarray, list[int], np.ndarray]:
    """object_to_world [F,4,4] from the fitted frames' P {frame: object_to_world} (world
    units): fitted frames exactly, the frames between two fits by SLERP / linear centre, the
    frames outside held at the nearest fit. The object frame is re-based to the world axes,
    its origin at the points' X [M,3] centroid in the first fit; the third value maps the
    fit's object coordinates to the re-based ones."""
    frames = sorted(P)
    c0 = X.mean(0) @ P[frames[0]][:3, :3].T + P[frames[0]][:3, 3]
    target = np.eye(4)
    target[:3, 3] = c0
    base = np.linalg.inv(P[frames[0]]) @ target  # P_f0 @ base = [I | c0]
    P = {f: T @ base for f, T in P.items()}
    rots = Rotation.from_matrix(np.stack([P[f][:3, :3] for f in frames]))
    out = np.zeros((n_frames, 4, 4))
    out[:, 3, 3] = 1
    fr = np.asarray(frames, np.float64)
    q = np.clip(np.arange(n_frames, dtype=np.float64), fr[0], fr[-1])
    out[:, :3, :3] = (Slerp(fr, rots)(q).as_matrix() if len(frames) > 1 else
                      np.repeat(P[frames[0]][None, :3, :3], n_frames, 0))
    for k in range(3):
        out[:, k, 3] = np.interp(q, fr, [P[f][k, 3] for f in frames])
    return out, frames, np.linalg.inv(base)


def _six_dof_world(fit: ObjectFit, world_to_camera: np.ndarray, scale: float) -> dict[int, np.ndarray]:
    P = {}
    for f, T in fit.poses.items():
        T = T.copy()
        T[:3, 3] *= scale
        P[f] = np.linalg.inv(world_to_camera[f]) @ T
    return P


def _best_planar(fit: ObjectFit, by_frame, K, world_to_camera, normal, offset, threshold_px):
    """(planar fit, its 6-dof start): the planar refit of each 6-dof start (at its own contact
    scale) with the smallest median residual, as object_sfm ranks its starts; a start posing
    fewer frames than the best 6-dof one is left out. (None, None) when none refits."""
    best, start = None, None
    for f6 in fit.starts or [fit]:
        if len(f6.poses) < len(fit.poses):
            continue
        s = ground_scale(f6, world_to_camera, normal, offset)
        if s is None:
            continue
        p = planar_poses(f6, by_frame, K, world_to_camera, normal, offset, s, threshold_px)
        if len(p.residuals_px) and (best is None or np.median(p.residuals_px) < np.median(best.residuals_px)):
            best, start = p, f6
    return best, start


def bic(cost_px2: float, n_obs: int, n_params: int, sigma_px: float) -> float:
    """Bayesian information criterion of a reprojection model: its robust sum of squares in
    units of the per-coordinate noise variance plus k ln(n), n the scalar residuals."""
    return cost_px2 / sigma_px ** 2 + n_params * np.log(2 * n_obs)


def _longest(xy: np.ndarray, frame: np.ndarray, n_max: int, seed: int):
    """At most n_max tracks, the longest first (ties drawn at random): the bundle adjustment's
    cost grows with the tracks, its information with their length."""
    if len(xy) <= n_max:
        return xy, frame
    L = (frame >= 0).sum(1) + np.random.default_rng(seed).uniform(0, 0.5, len(xy))
    keep = np.sort(np.argsort(-L, kind="stable")[:n_max])
    return xy[keep], frame[keep]


def track_step(frame: np.ndarray) -> int:
    """The frame step of the tracks' consecutive observations (the pairs' delta t: matched at
    t and t + 2, a track holds every other frame), their median; 1 without any."""
    f = np.asarray(frame)
    if f.ndim != 2 or f.shape[1] < 2:
        return 1
    ok = (f[:, 1:] >= 0) & (f[:, :-1] >= 0)
    d = (f[:, 1:] - f[:, :-1])[ok]
    d = d[d > 0]
    return int(np.median(d)) if len(d) else 1


def covered_frames(seen: list[int], fitted: list[int], step: int) -> list[int]:
    """The frames of `seen` with a fitted frame within `step` frames, between the first and
    the last fit. Why not the fitted frames alone: with pairs at t and t + 2 the tracks of
    odd and even frames never meet, so one object fit poses every other frame, and the
    frames between two fits take the interpolated pose (_world_track) of a motion sampled
    at the matcher's own step (DAVIS car-shadow, delta t 2: 19 of 40 frames posed, median
    residual 0.12 px)."""
    if not fitted:
        return []
    fit = np.asarray(sorted(fitted))
    out = []
    for f in seen:
        if fit[0] <= f <= fit[-1] and np.min(np.abs(fit - f)) <= step:
            out.append(f)
    return out


def fit_rigid(object_id: int, xy: np.ndarray, frame: np.ndarray, K: np.ndarray,
              world_to_camera: np.ndarray, ground: tuple[np.ndarray, float] | None,
              noise_px: float | None, *, max_noise_ratio: float = 2.0, noise_floor_px: float = 0.05,
              threshold_px: float = 2.0, min_tracks: int = 30, min_coverage: float = 0.5,
              max_tracks: int = 400, seed: int = 0) -> RigidResult:
    """One object's verdict and pose track. xy [N,L,2] / frame [N,L]: its tracks (stage 02's
    pairs chained, motion/multiview/tracks.py); world_to_camera [F,4,4]; ground (normal [3],
    offset) or None; noise_px: static_noise (None: unknown -> undecided)."""
    res = RigidResult(object_id, "undecided", "", tracks=len(xy))
    if len(xy) < min_tracks:
        res.why = f"{len(xy)} tracks (< {min_tracks}): too few to fit"
        return res
    if noise_px is None:
        res.why = "no static tracks to measure the noise against"
        return res
    seen = sorted({int(f) for f in frame[frame >= 0]})
    xy, frame = _longest(xy, frame, max_tracks, seed)
    fit = object_poses(xy, frame, K, threshold_px)
    res.fitted_frames = sorted(fit.poses)
    covered = covered_frames(seen, sorted(fit.poses), track_step(frame))
    if not fit.ok or len(covered) < min_coverage * len(seen) or len(fit.residuals_px) == 0:
        res.verdict = "non-rigid"
        res.why = (f"one rigid motion poses {len(fit.poses)} of the {len(seen)} frames it is tracked in, "
                   f"{len(covered)} within a track step of one (< {min_coverage:g} of them)")
        return res
    res.noise_px = float(noise_px)
    yard = max(noise_px, noise_floor_px)
    s = None
    if ground is not None:
        normal, offset = np.asarray(ground[0], np.float64), float(ground[1])
        s = ground_scale(fit, world_to_camera, normal, offset)
    med6 = float(np.median(fit.residuals_px))
    model, med, planar = "6-dof", med6, None
    if s is not None:
        planar, start = _best_planar(fit, observations(xy, frame), K, world_to_camera, normal, offset,
                              threshold_px)
    if planar is not None:
        # the same observations (its start's) under both models: the planar one is kept unless its extra
        # misfit outweighs the 3 dof per frame it saves (BIC, sigma from the static noise)
        sigma = yard / np.sqrt(2 * np.log(2))  # median |r| of 2D Gaussian noise = 1.177 sigma
        res.bic = {"planar": bic(planar.cost_px2, planar.n_obs, planar.n_params, sigma),
                   "6-dof": bic(start.cost_px2, start.n_obs, start.n_params, sigma)}
        if res.bic["planar"] <= res.bic["6-dof"]:
            model, med = "planar", float(np.median(planar.residuals_px))
    res.model, res.residual_px = model, med
    res.ratio = med / yard
    if res.ratio > max_noise_ratio:
        res.verdict = "non-rigid"
        res.why = (f"median reprojection {med:.3g} px under one rigid motion ({model}) = {res.ratio:.2f} x "
                   f"the static tracks' {noise_px:.3g} px (> {max_noise_ratio:g})")
        return res
    if ground is None:
        res.why = "rigid to the noise, but no ground plane to fix its scale"
        return res
    if s is None:
        res.why = "rigid to the noise, but its points do not reach below the cameras: no ground scale"
        return res
    if model == "planar":
        P, X = planar.object_to_world, planar.points[np.isfinite(planar.points[:, 0])]
        s = ground_scale(start, world_to_camera, normal, offset)
        X6 = start.points[np.isfinite(start.points[:, 0])] * s
        # the planar BA moves the scale off the 6-dof contact's: report the size it settled at
        res.scale = s * float(np.sqrt(X.var(0).sum() / max(X6.var(0).sum(), 1e-300)))
    else:
        P, X = _six_dof_world(fit, world_to_camera, s), fit.points[np.isfinite(fit.points[:, 0])] * s
        res.scale = s
    res.object_to_world, _, to_obj = _world_track(P, X, len(world_to_camera))
    res.points = X @ to_obj[:3, :3].T + to_obj[:3, 3]
    res.verdict = "rigid"
    res.why = (f"median reprojection {med:.3g} px ({model}) = {res.ratio:.2f} x the static tracks' "
               f"{noise_px:.3g} px (<= {max_noise_ratio:g}); scale {res.scale:.4g} from the ground contact")
    return res
