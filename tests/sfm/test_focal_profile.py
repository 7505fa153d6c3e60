"""The focal profile (sfm/focal_profile.py) against the geometry: a camera that never turns
cannot fix its focal (x = f X/Z = (k f)(X/k)/Z exactly, whatever the translation), one that
turns can. Exact projections of known points plus 0.2 px noise, 384x216, f = 230 px."""
import numpy as np
import pycolmap
import pytest

from dshgs.sfm.focal_profile import REL_SIGMA_MAX, profile_focal

F, W, H = 230.0, 384, 216


def _yaw(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])  # about the camera's y (down)


def _model(yaw_deg: float, seed: int = 0, frames: int = 16) -> pycolmap.Reconstruction:
    """A camera driving 4 m forward (z) with a 0.3 m sideways sway, turning through
    -yaw_deg/2 .. +yaw_deg/2 about its vertical; 600 points 3-20 m ahead; SIMPLE_RADIAL
    camera at the true focal, points and poses at the truth, then one free bundle adjustment
    (focal refined): what 04 hands the profile."""
    rng = np.random.default_rng(seed)
    X = np.stack([rng.uniform(-8, 8, 600), rng.uniform(-3, 2, 600), rng.uniform(7, 24, 600)], 1)
    rec = pycolmap.Reconstruction()
    rec.add_camera(pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H,
                                   params=[F, W / 2, H / 2, 0.0], camera_id=1))
    tracks: dict[int, list[tuple[int, int]]] = {}
    for k in range(frames):
        s = k / (frames - 1)
        R = _yaw(np.radians(yaw_deg) * (s - 0.5))
        c = np.array([0.3 * np.sin(np.pi * s), 0.0, 4.0 * s])
        t = -R @ c
        cam = X @ R.T + t
        uv = F * cam[:, :2] / cam[:, 2:] + [W / 2, H / 2] + rng.normal(0, 0.2, (len(X), 2))
        seen = np.flatnonzero((cam[:, 2] > 0.5) & (uv[:, 0] > 0) & (uv[:, 0] < W)
                              & (uv[:, 1] > 0) & (uv[:, 1] < H))
        iid = k + 1
        rig = pycolmap.Rig(rig_id=iid)
        rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, 1))
        rec.add_rig(rig)
        frame = pycolmap.Frame(frame_id=iid, rig_id=iid)
        frame.add_data_id(pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, 1), iid))
        frame.rig_from_world = pycolmap.Rigid3d(np.hstack([R, t[:, None]]))
        rec.add_frame(frame)
        im = pycolmap.Image(name=f"{k:05d}.png", image_id=iid, camera_id=1, frame_id=iid)
        im.points2D = pycolmap.Point2DList([pycolmap.Point2D(uv[j]) for j in seen])
        rec.add_image(im)
        rec.register_frame(iid)
        for p2, j in enumerate(seen):
            tracks.setdefault(int(j), []).append((iid, p2))
    for j, obs in tracks.items():
        if len(obs) >= 2:
            rec.add_point3D(X[j], pycolmap.Track([pycolmap.TrackElement(i, p) for i, p in obs]),
                            np.zeros(3, np.uint8))
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = True
    opts.refine_extra_params = True
    opts.refine_principal_point = False
    opts.print_summary = False
    config = pycolmap.BundleAdjustmentConfig()
    for iid in rec.images:
        config.add_image(iid)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()
    return rec


def test_a_camera_that_never_turns_does_not_determine_its_focal():
    prof = profile_focal(_model(yaw_deg=0.0))
    assert not prof.determined and prof.rel_sigma > REL_SIGMA_MAX, prof.summary()
    # the cost does not rise: a 16 % wrong focal explains the images as well (noise aside)
    assert max(r["delta_chi2"] for r in prof.rows) < 3.0, prof.rows
    assert prof.noise_px == pytest.approx(0.2 * np.sqrt(2), rel=0.25)


def test_a_camera_that_turns_determines_its_focal_and_the_profile_brackets_the_truth():
    prof = profile_focal(_model(yaw_deg=20.0))
    assert prof.determined and prof.rel_sigma < 0.01, prof.summary()
    assert abs(prof.focal_px / F - 1) < 3 * prof.rel_sigma + 1e-3, prof.summary()
    # a parabola in log focal with its minimum at the adjusted focal
    chi = {r["scale"]: r["delta_chi2"] for r in prof.rows}
    assert min(chi.values()) == chi[1.0] == 0.0
    assert chi[0.86] > chi[0.93] > 10 and chi[1.16] > chi[1.075] > 10


def _result(rec: pycolmap.Reconstruction):
    from dshgs.sfm.colmap_model import poses_by_name
    from dshgs.sfm.reconstruction import SfmResult

    names = sorted(im.name for im in rec.images.values())
    poses = poses_by_name(rec)
    reg = {"camera": {"K_source": "guess", "refined": True},
           "frames": [{"file": f"frames/{n}"} for n in names], "warnings": []}
    return SfmResult("incremental", rec, [poses[n] for n in names], [f"frames/{n}" for n in names],
                     (W, H), None, reg, {})


def test_04_holds_an_undetermined_focal_at_the_guess_and_names_source_focal(caplog):
    import logging

    from dshgs.sfm.config import SfmConfig
    from dshgs.sfm.focal_profile import judge_focal
    from dshgs.sfm.reconstruction import cameras_json

    res = _result(_model(yaw_deg=0.0))
    guess = 1.2 * W
    info = judge_focal(res, SfmConfig(), logging.getLogger("t"), guess)
    assert info["source"] == "guessed" and info["held_at_px"] == pytest.approx(guess)
    cam = cameras_json(res)
    assert cam["K_source"] == "guessed" and cam["K"][0][0] == pytest.approx(guess)
    assert any("source.focal" in w for w in res.registration["warnings"])
    # the held focal explains the images as well as the true one did: the ambiguity is exact
    assert res.registration["reprojection_error_px"]["mean"] < 0.4


def test_04_keeps_a_determined_focal_as_estimated():
    import logging

    from dshgs.sfm.config import SfmConfig
    from dshgs.sfm.focal_profile import judge_focal
    from dshgs.sfm.reconstruction import cameras_json

    res = _result(_model(yaw_deg=10.0))
    info = judge_focal(res, SfmConfig(), logging.getLogger("t"), 1.2 * W)
    assert info["source"] == "estimated" and "held_at_px" not in info
    cam = cameras_json(res)
    assert cam["K_source"] == "estimated" and cam["K"][0][0] == pytest.approx(F, rel=0.02)
    assert res.registration["camera"]["focal"]["rel_sigma"] < 0.02
    # off when asked
    assert judge_focal(_result(_model(yaw_deg=0.0)), SfmConfig(focal_check=False),
                       logging.getLogger("t"), 1.2 * W) is None
