"""The export read the way other tools read it, on a small real run (tests/export_world.py:
ground-truth 04 with a distorted SIMPLE_RADIAL camera, the real 05 and 06):

- static.ply and a sliced PLY through plyfile with the reference 3DGS loader's logic
  (graphdeco-inria `GaussianModel.load_ply`: f_rest sorted by index, reshaped to
  [N, 3, (deg+1)^2 - 1], scales exp, rotations normalised, opacity sigmoid), against the
  stages' own checkpoints (normalised frame) mapped to world units in float64;
- dynamic.npz in world units, sliced at frame times, against 06's checkpoint;
- colmap/sparse/0 through pycolmap: one PINHOLE camera, every image present at its size,
  poses unchanged, images equal to COLMAP's undistortion of the frames, masks beside them;
- transforms.json against nerfstudio's documented fields and conventions;
- static.spz and sliced/*.spz (--format spz) against the PLYs, and the --web folder.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import export_world as W
from dshgs.export import export
from dshgs.export.locate import artifact_of

plyfile = pytest.importorskip("plyfile", reason="plyfile (pip install plyfile) reads PLYs as 3DGS does")
pycolmap = pytest.importorskip("pycolmap")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    p, store, scene = W.real_run(tmp_path_factory)
    out = export(p, store, tmp_path_factory.mktemp("export-tools") / "out", sliced=True, spz=True,
                 report=False)
    return p, store, scene, out


# ---------------------------------------------------------------- the reference 3DGS loader
def load_3dgs_ply(path: Path, max_sh_degree: int) -> dict:
    """graphdeco-inria gaussian-splatting scene/gaussian_model.py load_ply + activations."""
    el = plyfile.PlyData.read(str(path)).elements[0]
    xyz = np.stack([np.asarray(el["x"]), np.asarray(el["y"]), np.asarray(el["z"])], 1)
    opacities = np.asarray(el["opacity"])[..., None]
    dc = np.zeros((xyz.shape[0], 3, 1))
    for i in range(3):
        dc[:, i, 0] = np.asarray(el[f"f_dc_{i}"])
    extra = sorted([p.name for p in el.properties if p.name.startswith("f_rest_")], key=lambda x: int(x.split("_")[-1]))
    assert len(extra) == 3 * (max_sh_degree + 1) ** 2 - 3
    fe = np.zeros((xyz.shape[0], len(extra)))
    for i, name in enumerate(extra):
        fe[:, i] = np.asarray(el[name])
    fe = fe.reshape((fe.shape[0], 3, (max_sh_degree + 1) ** 2 - 1))
    scale_names = sorted([p.name for p in el.properties if p.name.startswith("scale_")], key=lambda x: int(x.split("_")[-1]))
    rot_names = sorted([p.name for p in el.properties if p.name.startswith("rot")], key=lambda x: int(x.split("_")[-1]))
    scales = np.stack([np.asarray(el[n]) for n in scale_names], 1)
    rots = np.stack([np.asarray(el[n]) for n in rot_names], 1).astype(np.float64)
    q = rots / np.linalg.norm(rots, axis=1, keepdims=True)  # build_rotation
    r, x, y, z = q.T
    R = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - r * z), 2 * (x * z + r * y),
                  2 * (x * y + r * z), 1 - 2 * (x * x + z * z), 2 * (y * z - r * x),
                  2 * (x * z - r * y), 2 * (y * z + r * x), 1 - 2 * (x * x + y * y)], 1).reshape(-1, 3, 3)
    L = R * np.exp(scales.astype(np.float64))[:, None, :]  # build_scaling_rotation
    return {"xyz": xyz.astype(np.float64), "opacity": 1 / (1 + np.exp(-opacities[:, 0].astype(np.float64))),
            "dc": dc[:, :, 0], "rest": fe.transpose(0, 2, 1), "cov": L @ L.transpose(0, 2, 1)}


def _checkpoint(p, store, stage):
    return torch.load(artifact_of(p, store, stage) / "checkpoint.pt", map_location="cpu", weights_only=True)


def _norm(blob):
    return np.asarray(blob["normalization"]["center"], np.float64), float(blob["normalization"]["scale"])


def _close(a, b, rel=1e-4, what=""):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape, (what, a.shape, b.shape)
    err = np.abs(a - b).max() if a.size else 0.0
    assert err <= rel * max(np.abs(b).max() if b.size else 0.0, 1e-6), (what, err)


def _static_reference(p, store):
    """05's checkpoint Gaussians in world units, float64 (x / s + c, Sigma / s^2)."""
    blob = _checkpoint(p, store, "05_static")
    c, s = _norm(blob)
    prm = {k: v.double().numpy() for k, v in blob["model"]["params"].items()}
    from dshgs.raster.projection import covariance_from_quat_scale

    cov = covariance_from_quat_scale(torch.from_numpy(prm["quats"]), torch.from_numpy(np.exp(prm["scales"]))).numpy()
    return {"xyz": prm["means"] / s + c, "cov": cov / s ** 2, "dc": prm["sh0"][:, 0], "rest": prm["shN"],
            "opacity": 1 / (1 + np.exp(-prm["opacities"])), "degree": int(blob["model"]["max_sh_degree"])}


def _dynamic_reference(p, store, t: float):
    """06's checkpoint 4D Gaussians sliced at t (float64, 4DGS conditional), culled at
    p(t) < 0.05, mapped to world units."""
    from dshgs.gaussians4d import sh4d, slicing

    blob = _checkpoint(p, store, "06_dynamic")
    c, s = _norm(blob)
    prm = {k: v.double() for k, v in blob["model"]["params"].items()}
    m4 = torch.cat([prm["means"], prm["times"][:, None]], 1)
    mean, cov, marg = slicing.slice_at(m4, prm["log_scales"], prm["q_left"], prm["q_right"], t)
    keep = marg >= slicing.CULL_THRESHOLD
    sh = sh4d.coefficients_at(prm["sh"][keep], prm["times"][keep], t, blob["model"]["sh_degree"],
                              blob["model"]["time_degree"], blob["model"]["time_period"])
    return {"xyz": mean[keep].numpy() / s + c, "cov": cov[keep].numpy() / s ** 2,
            "opacity": (torch.sigmoid(prm["opacity_logits"]) * marg)[keep].numpy(), "dc": sh[:, 0].numpy(),
            "rest": sh[:, 1:].numpy(), "n": len(prm["means"])}


# ---------------------------------------------------------------- the Gaussians
def test_static_ply_is_the_static_layer_in_world_units(run):
    p, store, _, out = run
    ref = _static_reference(p, store)
    demoted = json.loads((artifact_of(p, store, "06_dynamic") / "metrics.json").read_text())["demoted_gaussians"]
    g = load_3dgs_ply(out / "static.ply", ref["degree"])
    n = len(ref["xyz"])
    assert len(g["xyz"]) == n + demoted
    _close(g["xyz"][:n], ref["xyz"], 1e-5, "xyz")
    _close(g["cov"][:n], ref["cov"], 1e-4, "covariance")
    _close(g["opacity"][:n], ref["opacity"], 1e-5, "opacity")
    _close(g["dc"][:n], ref["dc"], 1e-6, "f_dc")
    _close(g["rest"][:n], ref["rest"], 1e-6, "f_rest")
    # the world is cameras.json's: the static points lie in front of the cameras
    cams = json.loads((out / "cameras.json").read_text())
    T = np.asarray(cams["frames"][0]["world_to_camera"])
    z = (g["xyz"] @ T[:3, :3].T + T[:3, 3])[:, 2]
    assert np.median(z) > 0


@pytest.mark.parametrize("frame", [0, 3, W.FRAMES - 1])
def test_sliced_ply_is_static_plus_dynamic_at_that_time(run, frame):
    p, store, _, out = run
    st, dy = _static_reference(p, store), _dynamic_reference(p, store, frame / (W.FRAMES - 1))
    assert dy["n"] > 0 and 0 < len(dy["xyz"]) <= dy["n"]
    assert sorted(f.name for f in (out / "sliced").glob("*.ply")) == [f"{i:05d}.ply" for i in range(W.FRAMES)]
    g = load_3dgs_ply(out / "sliced" / f"{frame:05d}.ply", st["degree"])
    ns = len(load_3dgs_ply(out / "static.ply", st["degree"])["xyz"])
    assert len(g["xyz"]) == ns + len(dy["xyz"])
    _close(g["xyz"][:len(st["xyz"])], st["xyz"], 1e-5, "static xyz")
    d = {k: v[ns:] for k, v in g.items()}
    _close(d["xyz"], dy["xyz"], 1e-5, "dynamic xyz")
    _close(d["cov"], dy["cov"], 2e-4, "dynamic covariance")
    _close(d["opacity"], dy["opacity"], 1e-4, "dynamic opacity x p(t)")
    _close(d["dc"], dy["dc"], 1e-5, "dynamic f_dc at t")
    _close(d["rest"], dy["rest"], 1e-5, "dynamic f_rest at t")


def test_dynamic_npz_is_in_world_units(run):
    from dshgs.gaussians4d.model import Gaussians4D

    p, store, _, out = run
    with np.load(out / "dynamic.npz", allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    assert str(d["coords"]) == "world" and int(d["format"]) == 2 and float(d["fps"]) >= 0  # 0: unknown
    model = Gaussians4D.from_npz(d)
    for frame in (0, 5):
        t = frame / (int(d["n_frames"]) - 1)
        ref = _dynamic_reference(p, store, t)
        s = model.at_time(t)
        _close(s["means"].numpy(), ref["xyz"], 1e-5, "sliced means")
        _close(s["covars"].numpy(), ref["cov"], 2e-4, "sliced covariance")
        _close(s["opacities"].numpy(), ref["opacity"], 1e-4, "opacity x p(t)")


def test_merged_static_pads_sh_and_appends_demoted(tmp_path):
    from dshgs.export.splats import merged_static, write_layer_ply
    from dshgs.gaussians4d.static_layer import StaticLayer

    g = torch.Generator().manual_seed(1)
    a = StaticLayer(torch.randn(5, 3, generator=g), torch.randn(5, 3, generator=g), torch.randn(5, 4, generator=g),
                    torch.randn(5, generator=g), torch.randn(5, 4, 3, generator=g))  # SH degree 1
    b = StaticLayer(torch.randn(2, 3, generator=g), torch.randn(2, 3, generator=g), torch.randn(2, 4, generator=g),
                    torch.randn(2, generator=g), torch.randn(2, 1, 3, generator=g))  # degree 0
    write_layer_ply(tmp_path / "a.ply", a)
    write_layer_ply(tmp_path / "b.ply", b)
    write_layer_ply(tmp_path / "empty.ply", StaticLayer.empty(0))
    merged, n = merged_static(tmp_path / "a.ply", tmp_path / "b.ply")
    assert n == 2 and len(merged) == 7
    ref = load_3dgs_ply(tmp_path / "a.ply", 1)
    write_layer_ply(tmp_path / "m.ply", merged)
    m = load_3dgs_ply(tmp_path / "m.ply", 1)
    _close(m["xyz"], np.concatenate([a.means.numpy(), b.means.numpy()]), 1e-7)
    _close(m["rest"][:5], ref["rest"], 1e-7)
    assert np.all(m["rest"][5:] == 0) and np.allclose(m["dc"][5:], b.sh[:, 0].numpy())
    same, n0 = merged_static(tmp_path / "a.ply", tmp_path / "empty.ply")
    assert n0 == 0 and len(same) == 5


# ---------------------------------------------------------------- COLMAP project
def test_colmap_project_is_pinhole_with_undistorted_images_and_masks(run):
    from dshgs.export.colmap_output import undistortion_map

    p, store, _, out = run
    orig = pycolmap.Reconstruction(str(artifact_of(p, store, "04_sfm") / "sparse"))
    rec = pycolmap.Reconstruction(str(out / "colmap" / "sparse" / "0"))
    assert len(rec.cameras) == 1
    cam = next(iter(rec.cameras.values()))
    ocam = next(iter(orig.cameras.values()))
    assert cam.model.name == "PINHOLE" and ocam.model.name == "SIMPLE_RADIAL"  # 3DGS: PINHOLE / SIMPLE_PINHOLE only
    assert rec.num_reg_images() == orig.num_reg_images() == W.FRAMES
    assert len(rec.points3D) == len(orig.points3D) > 0
    mx, my = undistortion_map(ocam, cam)
    frames = artifact_of(p, store, "source") / "frames"
    masks = out / "masks"
    moved = []
    # the poses are 05's refined ones (pose_opt), as in the exported cameras.json
    refined = {Path(f["file"]).name: np.asarray(f["world_to_camera"])
               for f in json.loads((out / "cameras.json").read_text())["frames"] if f.get("pose_refined")}
    assert len(refined) == W.FRAMES
    for im in rec.images.values():
        np.testing.assert_allclose(im.cam_from_world().matrix(), refined[im.name][:3], atol=1e-9)
        img = cv2.imread(str(out / "colmap" / "images" / im.name), cv2.IMREAD_COLOR)
        assert img.shape == (cam.height, cam.width, 3), im.name
        # the same pixel mapping as COLMAP's undistorter (both bilinear): our mask map is right
        src = cv2.imread(str(frames / im.name), cv2.IMREAD_COLOR)
        mine = cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        inside = (mx > 1) & (my > 1) & (mx < src.shape[1] - 2) & (my < src.shape[0] - 2)
        diff = np.abs(mine.astype(np.float64) - img)[inside]
        assert diff.mean() < 1.5, (im.name, diff.mean())
        moved.append(np.abs(cv2.resize(src, (cam.width, cam.height)).astype(np.float64) - img)[inside].mean())
        # masks beside the images: 255 = use (static), 0 = ignore (dynamic), undistorted the same way
        m = cv2.imread(str(out / "colmap" / "masks" / im.name), cv2.IMREAD_GRAYSCALE)
        assert m.shape == (cam.height, cam.width) and set(np.unique(m)) <= {0, 255}
        dyn = cv2.imread(str(masks / im.name), cv2.IMREAD_GRAYSCALE)
        want = cv2.remap(255 - dyn, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        assert np.array_equal(m, want), im.name
    assert np.mean(moved) > 2.0  # the distortion was real: undistorted images differ from the frames
    # 3D points project to the same scene point through either camera
    X = np.array([pt.xyz for pt in rec.points3D.values()])[:200]
    im = next(iter(rec.images.values()))
    xc = X @ im.cam_from_world().rotation.matrix().T + im.cam_from_world().translation
    xc = xc[xc[:, 2] > 0]
    up, ud = cam.img_from_cam(xc), ocam.img_from_cam(xc)
    ok = (up[:, 0] > 1) & (up[:, 1] > 1) & (up[:, 0] < cam.width - 2) & (up[:, 1] < cam.height - 2)
    sx = cv2.remap(mx, up[ok, :1].astype(np.float32) - 0.5, up[ok, 1:].astype(np.float32) - 0.5, cv2.INTER_LINEAR)
    sy = cv2.remap(my, up[ok, :1].astype(np.float32) - 0.5, up[ok, 1:].astype(np.float32) - 0.5, cv2.INTER_LINEAR)
    np.testing.assert_allclose(np.concatenate([sx, sy], 1) + 0.5, ud[ok], atol=0.02)


def test_transforms_json_has_nerfstudio_fields_and_conventions(run):
    p, store, _, out = run
    d = json.loads((out / "transforms.json").read_text())
    for k in ("camera_model", "fl_x", "fl_y", "cx", "cy", "w", "h", "frames"):
        assert k in d, k
    # nerfstudio's CAMERA_MODEL_TO_TYPE keys (cameras/cameras.py)
    assert d["camera_model"] in ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE")
    rec = pycolmap.Reconstruction(str(out / "colmap" / "sparse" / "0"))
    cam = next(iter(rec.cameras.values()))
    K = cam.calibration_matrix()
    assert (d["fl_x"], d["fl_y"], d["cx"], d["cy"], d["w"], d["h"]) == (K[0, 0], K[1, 1], K[0, 2], K[1, 2], cam.width, cam.height)
    assert len(d["frames"]) == W.FRAMES
    by_name = {im.name: im for im in rec.images.values()}
    for f in d["frames"]:
        img = cv2.imread(str(out / f["file_path"]))
        assert img is not None and img.shape[:2] == (d["h"], d["w"]), f["file_path"]
        mask = cv2.imread(str(out / f["mask_path"]), cv2.IMREAD_GRAYSCALE)
        assert mask is not None and mask.shape == (d["h"], d["w"])
        T = np.asarray(f["transform_matrix"], np.float64)
        assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
        im = by_name[Path(f["file_path"]).name]
        w2c = np.eye(4)
        w2c[:3] = im.cam_from_world().matrix()
        # camera-to-world, OpenGL axes: the centre is the camera's, the camera looks down -z, y is up
        np.testing.assert_allclose(T[:3, 3], im.projection_center(), atol=1e-9)
        np.testing.assert_allclose(-T[:3, 2], w2c[2, :3], atol=1e-9)
        np.testing.assert_allclose(-T[:3, 1], w2c[1, :3], atol=1e-9)
        np.testing.assert_allclose(np.linalg.inv(T @ np.diag([1, -1, -1, 1])), w2c, atol=1e-9)
    assert (out / d["ply_file_path"]).is_file()
    s = json.loads((out / "summary.json").read_text())
    assert "transforms.json" in s["exported"] and "colmap/sparse/0" in s["exported"]


NERFSTUDIO_PARSE = r"""
import json, sys
from pathlib import Path
import torch
if not hasattr(torch.jit, "script"):
    # nerfstudio 1.1.5 decorates a few camera helpers with @torch.jit.script, which torch 2.16
    # removed; scripting only compiles them, so the plain functions give the same numbers
    torch.jit.script = lambda fn: fn
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
conf = NerfstudioDataParserConfig(data=Path(sys.argv[1]), orientation_method="none", center_method="none",
                                  auto_scale_poses=False, scale_factor=1.0, eval_mode="all", load_3D_points=False)
out = conf.setup().get_dataparser_outputs(split="train")
c = out.cameras
print(json.dumps({"images": [str(p) for p in out.image_filenames],
                  "masks": [str(p) for p in (out.mask_filenames or [])],
                  "fx": c.fx.flatten().tolist(), "fy": c.fy.flatten().tolist(), "cx": c.cx.flatten().tolist(),
                  "cy": c.cy.flatten().tolist(), "w": c.width.flatten().tolist(), "h": c.height.flatten().tolist(),
                  "camera_type": c.camera_type.flatten().tolist(), "c2w": c.camera_to_worlds.tolist(),
                  "scale": float(out.dataparser_scale)}))
"""


def test_nerfstudios_own_dataparser_reads_transforms_json(run):
    """nerfstudio's Nerfstudio dataparser (the one `ns-train ... nerfstudio-data` uses), run on
    the export with its re-orientation and scaling off, gives back our cameras: every frame, its
    image and mask, the intrinsics, and camera-to-world equal to the COLMAP poses."""
    import os
    import subprocess
    import sys

    parser = os.environ.get("DSHGS_NERFSTUDIO_PATH") or str(Path(sys.prefix) / "nerfstudio-parser")
    if not (Path(parser) / "nerfstudio").is_dir():
        pytest.skip(f"nerfstudio's dataparser is not installed at {parser} (make setup puts it there: "
                    "pip install --no-deps --target ... nerfstudio)")
    p, store, _, out = run
    res = subprocess.run([sys.executable, "-c", NERFSTUDIO_PARSE, str(out)], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": parser}, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    ns = json.loads(res.stdout.strip().splitlines()[-1])
    d = json.loads((out / "transforms.json").read_text())
    assert len(ns["images"]) == len(d["frames"]) == W.FRAMES
    assert [Path(f).resolve() for f in ns["images"]] == [(out / f["file_path"]).resolve() for f in d["frames"]]
    assert [Path(f).resolve() for f in ns["masks"]] == [(out / f["mask_path"]).resolve() for f in d["frames"]]
    rec = pycolmap.Reconstruction(str(out / "colmap" / "sparse" / "0"))
    cam = next(iter(rec.cameras.values()))
    K = cam.calibration_matrix()
    for key, want in (("fx", K[0, 0]), ("fy", K[1, 1]), ("cx", K[0, 2]), ("cy", K[1, 2]),
                      ("w", cam.width), ("h", cam.height)):
        np.testing.assert_allclose(ns[key], want, rtol=1e-6, err_msg=key)  # nerfstudio holds float32
    assert set(ns["camera_type"]) == {1}  # CameraType.PERSPECTIVE
    assert ns["scale"] == 1.0
    by_name = {im.name: im for im in rec.images.values()}
    for f, c2w in zip(d["frames"], ns["c2w"]):
        im = by_name[Path(f["file_path"]).name]
        w2c = np.eye(4)
        w2c[:3] = im.cam_from_world().matrix()
        want = np.linalg.inv(w2c) @ np.diag([1, -1, -1, 1])  # OpenCV -> nerfstudio's OpenGL axes
        np.testing.assert_allclose(np.asarray(c2w), want[:3], atol=1e-5)


def test_a_camera_without_distortion_becomes_pinhole():
    """COLMAP's undistorter leaves a SIMPLE_RADIAL camera with k = 0 (04's rotation-only
    path writes one) as it is; the project must still be PINHOLE / SIMPLE_PINHOLE."""
    from dshgs.export.colmap_output import as_pinhole

    rec = pycolmap.Reconstruction()
    rec.add_camera(pycolmap.Camera(model="SIMPLE_RADIAL", width=480, height=270,
                                   params=[973.8, 240.0, 135.0, 0.0], camera_id=1))
    rec.add_camera(pycolmap.Camera(model="SIMPLE_RADIAL", width=480, height=270,
                                   params=[500.0, 240.0, 135.0, -0.05], camera_id=2))
    assert as_pinhole(rec) == 1
    assert rec.cameras[1].model.name == "SIMPLE_PINHOLE"
    assert [float(v) for v in rec.cameras[1].params] == [973.8, 240.0, 135.0]
    assert rec.cameras[2].model.name == "SIMPLE_RADIAL"  # real distortion is the undistorter's job


# ---------------------------------------------------------------- SPZ and the web folder
def test_spz_files_are_the_plys_within_spz_quantisation(run):
    from dshgs.export import spz
    from dshgs.export.splats import read_ply_layer

    out = run[3]
    assert sorted(f.name for f in (out / "sliced").glob("*.spz")) == [f"{i:05d}.spz" for i in range(W.FRAMES)]
    for ply, spz_file in ((out / "static.ply", out / "static.spz"),
                          (out / "sliced" / "00002.ply", out / "sliced" / "00002.spz")):
        layer, back = read_ply_layer(ply), spz.read_spz(spz_file)
        assert back["means"].shape == tuple(layer.means.shape)
        bits = spz.fractional_bits(layer.means.numpy())
        assert np.abs(back["means"] - layer.means.numpy()).max() <= 0.5 / (1 << bits) + 1e-6
        assert np.abs(back["log_scales"] - layer.log_scales.clamp(-10, 5.9).numpy()).max() <= 1 / 32 + 1e-6
        assert spz_file.stat().st_size < ply.stat().st_size / 3


def test_web_folder_of_a_real_export(run, tmp_path):
    from dshgs.export.web import write_web

    out = run[3]
    info = write_web(out, tmp_path / "web")
    with np.load(out / "dynamic.npz") as z:
        n_dyn = len(z["opacity"])
    assert 0 < info["dynamic"] <= n_dyn and info["static"] > 0
    assert info["bytes"] < (out / "static.ply").stat().st_size + (out / "dynamic.npz").stat().st_size
