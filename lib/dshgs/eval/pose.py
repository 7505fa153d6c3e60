"""Camera pose errors after a similarity (Sim3) alignment.

Poses are `world_to_camera` 4x4 matrices in OpenCV axes; a camera's centre is
c = -R^T t. The estimated world is mapped onto the ground-truth one by the Sim3
(s, R, t) with c_gt ~= s R c_est + t (Umeyama 1991), fitted on the camera centres of
the registered frames. An estimated camera then has the aligned rotation R_est R^T.
Where the centres do not pin that rotation down (a nearly straight or a fixed camera
path, or centre noise large against the path's spread), the rotation error is taken
after aligning the orientations themselves instead, and the output says which.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import DshgsError

# A trajectory whose centres spread less than this fraction along their second
# principal axis is treated as a line: the Sim3 rotation about that line is then
# not determined by the centres, so rotations are aligned by the orientations.
COLLINEAR_RATIO = 1e-2
# The Sim3 rotation is only used for the rotation error when the centres pin it down to
# better than this (1-sigma, from the centre residuals and the GT spread): on a nearly
# straight trajectory a centre error of 0.15% of its length tilted it by 2 degrees
# (measured on the synth courtyard scene), which is not a rotation error of the cameras.
SIM3_ROT_TOL_DEG = 0.05


def umeyama_sim3(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~= s R src + t of point sets src, dst [N,3].

    Returns (s, R [3,3] with det +1, t [3]). Minimises sum ||dst_i - (s R src_i + t)||^2.
    Raises DshgsError for fewer than 3 points or when src has no spread (scale undefined).
    With collinear points the rotation about the line is arbitrary (any minimiser).
    """
    x = np.asarray(src, dtype=np.float64)
    y = np.asarray(dst, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape != y.shape:
        raise DshgsError(f"umeyama_sim3: expected two [N,3] arrays of equal size, got {x.shape} and {y.shape}")
    n = x.shape[0]
    if n < 3:
        raise DshgsError(f"umeyama_sim3: needs at least 3 points, got {n}")
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    var_x = float((xc * xc).sum() / n)
    scale_ref = max(float(np.abs(x).max()), 1.0)
    if var_x <= (1e-12 * scale_ref) ** 2:
        raise DshgsError("umeyama_sim3: source points coincide, the scale is undefined")
    cov = yc.T @ xc / n
    u, d, vt = np.linalg.svd(cov)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2] = -1.0  # reflection: flip the weakest axis so R is a rotation
    r = (u * sign) @ vt
    s = float((d * sign).sum() / var_x)
    t = my - s * r @ mx
    return s, r, t


def _split(pose: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(R [3,3], centre [3]) of a world_to_camera 4x4."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (4, 4) or not np.all(np.isfinite(p)):
        raise DshgsError(f"{name}: world_to_camera must be a finite 4x4 matrix, got shape {p.shape}")
    r, t = p[:3, :3], p[:3, 3]
    return r, -r.T @ t


def rotation_angle_deg(ra: np.ndarray, rb: np.ndarray) -> float:
    """Angle in degrees of ra rb^T; via ||ra - rb||_F = 2 sqrt(2) sin(theta/2), exact near 0."""
    chord = float(np.linalg.norm(ra - rb)) / (2.0 * math.sqrt(2.0))
    return math.degrees(2.0 * math.asin(min(1.0, chord)))


def _project_so3(m: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(m)
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    return (u * d) @ vt


def pose_errors(est_world_to_camera: list, gt_world_to_camera: list) -> dict:
    """Rotation error and ATE of estimated cameras against ground truth, after Sim3 alignment.

    est_world_to_camera: per frame a 4x4 (any array-like) or None for an unregistered frame.
    gt_world_to_camera:  per frame a 4x4 (None where the ground truth has no pose), same order.

    Returns
      rot_err_deg:  mean over registered frames of the angle between the aligned estimated
                    rotation R_est R^T and R_gt (degrees); also rot_err_deg_median / _max.
      ate:          RMSE of ||s R c_est + t - c_gt|| over registered frames (GT units).
      ate_rel:      ate / GT trajectory length (sum of distances between consecutive GT centres).
      registered:   frames with both an estimate and a GT pose; frames: frames with a GT pose.
      rot_align:    "sim3": the rotation of the Sim3, used when the centres determine it to
                    better than SIM3_ROT_TOL_DEG (sim3_rot_sigma_deg, a 1-sigma estimate from
                    the centre residuals and the GT spread); "orientation" otherwise (GT
                    centres nearly collinear or coincident, degenerate estimate, or centre
                    noise that would tilt the Sim3): the rotation best mapping the estimated
                    orientations onto the GT ones (chordal L2), which needs no centres.
      rot_err_deg_sim3, rot_err_deg_orient: the mean error under each alignment (None
                    where that alignment is undefined), both reported whichever is chosen.
      per_frame_rot_err_deg, per_frame_centre_err: lists (None where not registered).
      reason:       why figures are None, else None.
    Fewer than 3 registered frames -> every figure None. GT centres that coincide (a fixed
    camera) or estimated centres without spread -> ate and ate_rel None, rotation by orientation.
    """
    if len(est_world_to_camera) != len(gt_world_to_camera):
        raise DshgsError(
            f"pose_errors: {len(est_world_to_camera)} estimated poses but {len(gt_world_to_camera)} "
            "ground-truth poses; pass one entry per frame (None when missing)"
        )
    n = len(gt_world_to_camera)
    out: dict = {
        "rot_err_deg": None, "rot_err_deg_median": None, "rot_err_deg_max": None,
        "rot_err_deg_sim3": None, "rot_err_deg_orient": None, "sim3_rot_sigma_deg": None,
        "ate": None, "ate_rel": None, "sim3_scale": None, "rot_align": None,
        "registered": 0, "frames": 0,
        "per_frame_rot_err_deg": [None] * n, "per_frame_centre_err": [None] * n,
        "reason": None,
    }
    gt = [None if p is None else _split(p, f"ground-truth pose {i}") for i, p in enumerate(gt_world_to_camera)]
    est = [None if p is None else _split(p, f"estimated pose {i}") for i, p in enumerate(est_world_to_camera)]
    with_gt = [i for i in range(n) if gt[i] is not None]
    idx = [i for i in with_gt if est[i] is not None]
    out["frames"], out["registered"] = len(with_gt), len(idx)
    if len(idx) < 3:
        out["reason"] = f"only {len(idx)} registered frames with ground truth; at least 3 are needed"
        return out

    c_gt_all = np.array([gt[i][1] for i in with_gt])
    length = float(np.linalg.norm(np.diff(c_gt_all, axis=0), axis=1).sum())
    c_est = np.array([est[i][1] for i in idx])
    c_gt = np.array([gt[i][1] for i in idx])
    sv_gt = np.linalg.svd(c_gt - c_gt.mean(axis=0), compute_uv=False)
    spread_ref = max(float(np.abs(c_gt).max()), 1.0)
    gt_static = sv_gt[0] <= 1e-9 * spread_ref
    collinear = gt_static or sv_gt[1] <= COLLINEAR_RATIO * sv_gt[0]

    r_sim3 = None
    if gt_static:
        out["reason"] = "ground-truth camera centres coincide (fixed camera): ATE is undefined"
    else:
        try:
            s, r, t = umeyama_sim3(c_est, c_gt)
        except DshgsError as err:
            out["reason"] = f"estimated camera centres are degenerate ({err}): ATE is undefined"
        else:
            if s > 0 and np.isfinite(s):
                d = np.linalg.norm(c_est @ (s * r).T + t - c_gt, axis=1)
                out["ate"] = float(np.sqrt(np.mean(d * d)))
                out["ate_rel"] = out["ate"] / length if length > 0 else None
                out["sim3_scale"] = s
                for k, i in enumerate(idx):
                    out["per_frame_centre_err"][i] = float(d[k])
                r_sim3 = r
                # 1-sigma of the Sim3 rotation about its weakest axis (the first principal
                # axis of the GT centres, held by the spread along the other two), with the
                # per-axis centre noise estimated from the residuals (7 dof for the Sim3).
                noise = math.sqrt(float((d * d).sum()) / (3 * max(len(idx) - 7, 1)))
                lateral = math.hypot(sv_gt[1], sv_gt[2])
                out["sim3_rot_sigma_deg"] = (math.degrees(noise / lateral) if lateral > 0 else math.inf)
            else:
                out["reason"] = "Sim3 alignment is degenerate (estimated centres do not span the trajectory)"

    # argmax_Ra sum tr(R_gt^T R_est Ra^T) = proj_SO3(sum R_gt^T R_est): needs rotations only
    r_orient = _project_so3(sum(gt[i][0].T @ est[i][0] for i in idx))
    errs_orient = [rotation_angle_deg(est[i][0] @ r_orient.T, gt[i][0]) for i in idx]
    out["rot_err_deg_orient"] = float(np.mean(errs_orient))
    errs_sim3 = None
    if r_sim3 is not None and not collinear:
        errs_sim3 = [rotation_angle_deg(est[i][0] @ r_sim3.T, gt[i][0]) for i in idx]
        out["rot_err_deg_sim3"] = float(np.mean(errs_sim3))
    if errs_sim3 is not None and out["sim3_rot_sigma_deg"] <= SIM3_ROT_TOL_DEG:
        errs = errs_sim3
        out["rot_align"] = "sim3"
    else:
        errs = errs_orient
        out["rot_align"] = "orientation"
    for k, i in enumerate(idx):
        out["per_frame_rot_err_deg"][i] = errs[k]
    out["rot_err_deg"] = float(np.mean(errs))
    out["rot_err_deg_median"] = float(np.median(errs))
    out["rot_err_deg_max"] = float(np.max(errs))
    return out
