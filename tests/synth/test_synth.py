"""dshgs.synth: the synthetic scenes and their ground truth.

The checks that matter are written against independent float64 references in this
file (a ray/plane and ray/box caster built from scene.json, projection through
cameras.json), not against the renderer's own code.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from dshgs.errors import DshgsError
from dshgs.synth import SCENES, build_scene, generate, render_frame
from dshgs.synth.geometry import intersect_box, look_at, pixel_rays, project

SIZE = (160, 90)  # big enough for SIFT to find matches, small enough to be quick
FRAMES = 4


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("synth")
    return {name: generate(name, root / name, frames=FRAMES, size=SIZE, seed=0)
            for name in SCENES}


def _rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img[:, :, ::-1] if img.ndim == 3 else img


def _load(scene: Path, folder: str, i: int) -> np.ndarray:
    if folder == "depth":
        return np.load(scene / "depth" / f"{i:05d}.npy")
    return _rgb(scene / folder / f"{i:05d}.png")


def _cameras(scene: Path) -> tuple[dict, np.ndarray, np.ndarray]:
    cams = json.loads((scene / "cameras.json").read_text())
    K = np.array(cams["K"], dtype=np.float64)
    w2c = np.array([f["world_to_camera"] for f in cams["frames"]], dtype=np.float64)
    return cams, K, w2c


def _centre_rays(K, w2c, W, H):
    """Reference: world origin [3] and unit-z directions [H,W,3] through pixel centres
    (COLMAP convention: pixel (x, y) has its centre at (x + 0.5, y + 0.5))."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    pix = np.stack([xs + 0.5, ys + 0.5, np.ones_like(xs)], axis=-1)
    d_cam = pix @ np.linalg.inv(K).T
    R, t = w2c[:3, :3], w2c[:3, 3]
    return -R.T @ t, d_cam @ R  # rows are R^T d


def _reference_depth(meta: dict, K, w2c, W, H, frame: int, moving: bool = True):
    """z-depth [H,W] of the nearest plane or box, by intersecting the box faces one by
    one (a different method from the renderer's slab test)."""
    origin, d = _centre_rays(K, w2c, W, H)
    best = np.full((H, W), np.inf)
    for p in meta["planes"]:
        n, q = np.array(p["normal"]), np.array(p["point"])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((q - origin) @ n) / (d @ n)
            if p.get("z_max") is not None:  # a wall of finite height (openair): the sky above
                t = np.where(origin[2] + t * d[..., 2] <= p["z_max"], t, np.inf)
        best = np.where((t > 0) & (t < best), t, best)
    for b in meta["boxes"]:
        if b["moving"] and not moving:
            continue
        poses = np.array(b["object_to_world"])
        pose = poses[frame] if len(poses) > 1 else poses[0]
        half = np.array(b.get("half_extents_per_frame", [b["half_extents"]] * (frame + 1))[frame])
        R, c = pose[:3, :3], pose[:3, 3]
        o_l = (origin - c) @ R
        d_l = d @ R
        for axis in range(3):
            for sign in (-1.0, 1.0):
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = (sign * half[axis] - o_l[axis]) / d_l[..., axis]
                p = o_l + t[..., None] * d_l
                inside = np.all(np.abs(p) <= half * (1 + 1e-9) + 1e-9, axis=-1)
                best = np.where(inside & (t > 0) & (t < best), t, best)
    return best  # t is z-depth: d has camera-frame z = 1


# ---------------------------------------------------------------------------- layout

@pytest.mark.parametrize("name", SCENES)
def test_layout_sizes_and_intrinsics(scenes, name):
    scene = scenes[name]
    W, H = SIZE
    cams, K, w2c = _cameras(scene)
    assert (cams["width"], cams["height"]) == (W, H)
    assert cams["fps"] > 0
    assert len(cams["frames"]) == FRAMES and w2c.shape == (FRAMES, 4, 4)
    # 60 degree horizontal field of view (street: a wide lens, focal 0.67 x the width),
    # square pixels, COLMAP-centred principal point
    fx = 0.67 * W if name == "street" else W / (2 * np.tan(np.radians(30.0)))
    np.testing.assert_allclose(K, [[fx, 0, W / 2], [0, fx, H / 2], [0, 0, 1]], rtol=1e-12)
    for i, f in enumerate(cams["frames"]):
        assert f["file"] == f"frames/{i:05d}.png"
        np.testing.assert_allclose(w2c[i, 3], [0, 0, 0, 1])
        R = w2c[i, :3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    for folder in ("frames", "background"):
        assert sorted(p.name for p in (scene / folder).iterdir()) == [
            f"{i:05d}.png" for i in range(FRAMES)]
        assert _load(scene, folder, 0).shape == (H, W, 3)
        assert _load(scene, folder, 0).dtype == np.uint8
    for folder in ("masks", "shadows"):
        m = _load(scene, folder, FRAMES - 1)
        assert m.shape == (H, W) and m.dtype == np.uint8
        assert set(np.unique(m)) <= {0, 255}
    depth = _load(scene, "depth", 0)
    assert depth.shape == (H, W) and depth.dtype == np.float32
    # finite but for the sky (openair's, at infinity: +inf, never NaN)
    assert (np.isfinite(depth) | ((depth == np.inf) & (name == "openair"))).all() and depth.min() > 0.5
    meta = json.loads((scene / "scene.json").read_text())
    assert meta["scene"] == name and meta["seed"] == 0 and meta["frames"] == FRAMES
    assert np.linalg.norm(meta["light_direction"]) == pytest.approx(1.0)
    assert not list(scene.parent.glob(f".{name}.*")), "temporary folders left behind"


# ------------------------------------------------------------- frames vs background

def test_courtyard_frames_equal_background_outside_mask_and_shadow(scenes):
    scene = scenes["courtyard"]
    for i in range(FRAMES):
        frame, bg = _load(scene, "frames", i), _load(scene, "background", i)
        mask, shadow = _load(scene, "masks", i) > 0, _load(scene, "shadows", i) > 0
        assert mask.sum() > 100, f"frame {i}: moving objects hardly visible"
        assert shadow.sum() > 20, f"frame {i}: no visible shadow of a moving object"
        clean = ~mask & ~shadow
        np.testing.assert_array_equal(frame[clean], bg[clean])
        # inside the mask the moving objects are seen: the colour changes
        assert np.abs(frame[mask].astype(int) - bg[mask]).mean() > 10
        # shadows only take light away, and clearly so
        only_shadow = shadow & ~mask
        f, b = frame[only_shadow].astype(float), bg[only_shadow].astype(float)
        assert (f <= b).all()
        assert f.sum() / b.sum() < 0.8


def test_still_is_the_courtyard_without_movers(scenes):
    still, court = scenes["still"], scenes["courtyard"]
    _, _, w2c_still = _cameras(still)
    _, _, w2c_court = _cameras(court)
    np.testing.assert_array_equal(w2c_still, w2c_court)  # the same camera path
    meta = json.loads((still / "scene.json").read_text())
    assert not [b for b in meta["boxes"] if b["moving"]]
    for i in range(FRAMES):
        frame = _load(still, "frames", i)
        assert not _load(still, "masks", i).any()
        assert not _load(still, "shadows", i).any()
        np.testing.assert_array_equal(frame, _load(still, "background", i))
        # the same place: the courtyard's clean background is the still frame
        np.testing.assert_array_equal(frame, _load(court, "background", i))
    # the camera moves, so the frames differ
    assert np.abs(_load(still, "frames", 0).astype(int) - _load(still, "frames", FRAMES - 1)
                  ).mean() > 10


def test_openair_is_the_still_scene_under_a_flat_sky(scenes):
    """openair: still's camera path, nothing moves, walls 3 m high; every pixel whose centre
    ray passes over them is the sky colour exactly (no texture, no shading), at infinity."""
    air, still = scenes["openair"], scenes["still"]
    np.testing.assert_array_equal(_cameras(air)[2], _cameras(still)[2])
    meta = json.loads((air / "scene.json").read_text())
    sky = np.round(np.array(meta["sky"]) * 255)
    walls = [p for p in meta["planes"] if p["name"] != "ground"]
    assert all(p["z_max"] == 3.0 for p in walls) and not [b for b in meta["boxes"] if b["moving"]]
    for i in range(FRAMES):
        depth, frame = _load(air, "depth", i), _load(air, "frames", i)
        inf = np.isinf(depth)
        assert 0.1 < inf.mean() < 0.5, inf.mean()  # a real share of the frame is sky
        # supersamples of a sky pixel may clip a wall top at its edge: the interior is exact
        core = cv2.erode(inf.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert np.abs(frame[core].astype(float) - sky).max() <= 0.5
        assert not _load(air, "masks", i).any()


def test_tripod_camera_is_fixed_and_one_object_moves(scenes):
    scene = scenes["tripod"]
    _, _, w2c = _cameras(scene)
    for i in range(1, FRAMES):
        np.testing.assert_array_equal(w2c[i], w2c[0])
        np.testing.assert_array_equal(_load(scene, "background", i),
                                      _load(scene, "background", 0))
    meta = json.loads((scene / "scene.json").read_text())
    assert len([b for b in meta["boxes"] if b["moving"]]) == 1
    masks = [_load(scene, "masks", i) > 0 for i in range(FRAMES)]
    assert all(m.sum() > 100 for m in masks)
    # the same slider as in the courtyard: same texture, same path
    court = json.loads((scenes["courtyard"] / "scene.json").read_text())
    slider = [b for b in court["boxes"] if b["name"] == "slider"][0]
    assert [b for b in meta["boxes"] if b["moving"]][0] == slider
    inter = (masks[0] & masks[-1]).sum()
    union = (masks[0] | masks[-1]).sum()
    assert inter / union < 0.5, "the object should move across the view"


# ------------------------------------------------------- geometry ground truth

@pytest.mark.parametrize("name", ["courtyard", "tripod"])
def test_depth_matches_float64_reference_through_cameras_json(scenes, name):
    """depth/*.npy equals an independent float64 caster that reads only cameras.json and
    scene.json: checks K, the +0.5 pixel convention, world_to_camera and every pose."""
    scene = scenes[name]
    cams, K, w2c = _cameras(scene)
    meta = json.loads((scene / "scene.json").read_text())
    W, H = cams["width"], cams["height"]
    for i in range(FRAMES):
        ref = _reference_depth(meta, K, w2c[i], W, H, i)
        depth = _load(scene, "depth", i).astype(np.float64)
        sky = np.isinf(ref)
        assert np.array_equal(np.isinf(depth), sky), f"frame {i}: the sky differs"
        depth, ref = np.where(sky, 1.0, depth), np.where(sky, 1.0, ref)
        rel = np.abs(depth - ref) / ref
        # edge pixels may round to the other side of a box edge
        assert (rel < 1e-6).mean() > 0.9995, f"frame {i}: {(rel >= 1e-6).sum()} pixels off"
        # mask pixels are exactly where a moving box is nearer than the static scene
        # (at the pixel centre; the mask also counts pixels only partly covered)
        static = _reference_depth(meta, K, w2c[i], W, H, i, moving=False)
        mover_at_centre = ref < static * (1 - 1e-6)
        mask = _load(scene, "masks", i) > 0
        assert (mover_at_centre & ~mask).sum() == 0
        assert (mask & ~mover_at_centre).sum() < 0.2 * mover_at_centre.sum()


def test_static_box_corners_project_consistently_in_every_frame(scenes):
    """Corners and face centres of the static boxes, projected with K and world_to_camera,
    land on pixels whose depth is theirs (or something nearer occludes them)."""
    scene = scenes["courtyard"]
    cams, K, w2c = _cameras(scene)
    meta = json.loads((scene / "scene.json").read_text())
    W, H = cams["width"], cams["height"]
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    checked = matched = 0
    for i in range(FRAMES):
        depth = _load(scene, "depth", i)
        eye = -w2c[i, :3, :3].T @ w2c[i, :3, 3]
        for b in [b for b in meta["boxes"] if not b["moving"]]:
            pose, half = np.array(b["object_to_world"][0]), np.array(b["half_extents"])
            # face centres of faces turned towards the camera, and points just inside
            # each visible corner (a corner itself sits on a depth edge)
            pts = []
            for axis in range(3):
                for sign in (-1.0, 1.0):
                    n_local = np.zeros(3)
                    n_local[axis] = sign
                    centre = pose[:3, :3] @ (n_local * half) + pose[:3, 3]
                    dist = np.linalg.norm(eye - centre)
                    if (pose[:3, :3] @ n_local) @ (eye - centre) > 0.2 * dist:
                        pts.append(centre)
                        # inset by ~3 pixels' footprint so the pixel stays on the face
                        inset = 3.0 * dist / K[0, 0]
                        for s in signs:
                            local = s * np.maximum(half - inset, 0.0)
                            local[axis] = sign * half[axis]
                            pts.append(pose[:3, :3] @ local + pose[:3, 3])
            uv, z = project(K, w2c[i], np.array(pts))
            for (u, v), zi in zip(uv, z):
                x, y = int(np.floor(u)), int(np.floor(v))
                if not (0 <= x < W and 0 <= y < H):
                    continue
                checked += 1
                # the pixel centre is within half a pixel of the point: allow the depth
                # change across half a pixel of a slanted face
                if abs(depth[y, x] - zi) < 0.03 * zi:
                    matched += 1
                else:
                    assert depth[y, x] < zi, f"frame {i} {b['name']}: sees behind the box"
    assert checked >= 40
    assert matched >= 0.8 * checked


def test_sift_matches_agree_with_depth_and_cameras():
    """The images themselves move as the cameras say: SIFT keypoints of one frame, lifted
    with its depth and reprojected into a later frame, land on their matches there.
    (In memory, 40-frame path: the files' cameras are checked against depth above.)"""
    spec = build_scene("still", frames=40, size=SIZE)
    r0, r1 = render_frame(spec, 0), render_frame(spec, 3)
    K, w0, w1 = spec.K, spec.world_to_camera[0], spec.world_to_camera[3]
    sift = cv2.SIFT_create()

    def features(r):
        return sift.detectAndCompute(
            cv2.cvtColor(np.round(r.rgb * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY), None)

    (k0, d0), (k1, d1) = features(r0), features(r1)
    assert len(k0) > 100 and len(k1) > 100, "textures too weak for SIFT"
    pairs = cv2.BFMatcher().knnMatch(d0, d1, k=2)
    good = [m for m, n in pairs if m.distance < 0.75 * n.distance]
    assert len(good) > 40
    # OpenCV keypoints put pixel centres at integers; COLMAP at +0.5
    p0 = np.array([k0[m.queryIdx].pt for m in good]) + 0.5
    p1 = np.array([k1[m.trainIdx].pt for m in good]) + 0.5
    z = r0.depth[np.clip(p0[:, 1].astype(int), 0, SIZE[1] - 1),
                 np.clip(p0[:, 0].astype(int), 0, SIZE[0] - 1)]
    cam0 = np.linalg.inv(K) @ np.vstack([p0.T, np.ones(len(p0))]) * z
    world = w0[:3, :3].T @ (cam0 - w0[:3, 3:4])
    uv, _ = project(K, w1, world.T)
    err = np.linalg.norm(uv - p1, axis=1)
    assert np.median(err) < 0.5
    assert (err < 2.0).mean() > 0.8


def test_masks_lie_inside_projected_movers(scenes):
    """Every mask pixel lies in the image rectangle of a moving box's projected corners."""
    scene = scenes["courtyard"]
    cams, K, w2c = _cameras(scene)
    meta = json.loads((scene / "scene.json").read_text())
    W, H = cams["width"], cams["height"]
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    for i in range(FRAMES):
        allowed = np.zeros((H, W), bool)
        for b in [b for b in meta["boxes"] if b["moving"]]:
            pose = np.array(b["object_to_world"][i])
            half = np.array(b.get("half_extents_per_frame", [b["half_extents"]] * (i + 1))[i])
            corners = (signs * half) @ pose[:3, :3].T + pose[:3, 3]
            uv, z = project(K, w2c[i], corners)
            assert (z > 0).all()
            x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 1
            x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 1
            allowed[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = True
        mask = _load(scene, "masks", i) > 0
        assert mask.any() and not (mask & ~allowed).any()


# --------------------------------------------------------------- determinism, reuse

def test_deterministic_by_seed(tmp_path):
    a = generate("courtyard", tmp_path / "a", frames=2, size=(48, 27), seed=3)
    b = generate("courtyard", tmp_path / "b", frames=2, size=(48, 27), seed=3)
    c = generate("courtyard", tmp_path / "c", frames=2, size=(48, 27), seed=4)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) == 2 * 5 + 2
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    # the seed changes textures, not geometry
    assert (a / "cameras.json").read_bytes() == (c / "cameras.json").read_bytes()
    np.testing.assert_array_equal(_load(a, "depth", 1), _load(c, "depth", 1))
    assert np.abs(_load(a, "frames", 0).astype(int) - _load(c, "frames", 0)).mean() > 10


def test_output_folder_rules(tmp_path):
    out = tmp_path / "scene"
    generate("tripod", out, frames=3, size=(32, 18))
    # an earlier output of the same scene is replaced, not mixed with the new one
    generate("tripod", out, frames=2, size=(40, 20))
    assert len(list((out / "frames").iterdir())) == 2
    assert _load(out, "frames", 0).shape == (20, 40, 3)
    with pytest.raises(DshgsError, match="tripod"):
        generate("courtyard", out, frames=2, size=(32, 18))
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(DshgsError, match="not empty"):
        generate("still", other, frames=2, size=(32, 18))
    assert (other / "notes.txt").read_text() == "mine"
    empty = tmp_path / "empty"
    empty.mkdir()
    generate("still", empty, frames=1, size=(32, 18))
    assert (empty / "cameras.json").exists()
    with pytest.raises(DshgsError, match="unknown scene"):
        generate("garden", tmp_path / "x")
    with pytest.raises(DshgsError, match="frames"):
        generate("still", tmp_path / "x", frames=0)
    with pytest.raises(DshgsError, match="seed"):
        generate("still", tmp_path / "x", seed=-1)
    with pytest.raises(DshgsError, match="size"):
        generate("still", tmp_path / "x", size=(0, 10))
    assert not (tmp_path / "x").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "other", "scene"]


# ------------------------------------------------------------------ geometry units

def test_look_at_and_pixel_rays_follow_opencv_and_colmap():
    w2c = look_at(np.array([0.0, 0.0, 1.0]), np.array([0.0, 5.0, 1.0]))
    K = np.array([[100.0, 0, 40.0], [0, 100.0, 30.0], [0, 0, 1]])
    pts = np.array([[0.0, 5.0, 1.0], [1.0, 5.0, 1.0], [0.0, 5.0, 2.0]])
    uv, z = project(K, w2c, pts)
    np.testing.assert_allclose(uv[0], [40.0, 30.0])   # straight ahead: principal point
    np.testing.assert_allclose(uv[1], [60.0, 30.0])   # world +x: image right
    np.testing.assert_allclose(uv[2], [40.0, 10.0])   # world up: image up (y down)
    np.testing.assert_allclose(z, 5.0)
    origin, d = pixel_rays(K, w2c, 80, 60, np.array([[0.5, 0.5]]))
    np.testing.assert_allclose(origin, [0, 0, 1], atol=1e-12)
    # pixel (0, 0)'s centre is (0.5, 0.5); the ray through it has camera z = 1
    cam = w2c[:3, :3] @ d[0]
    np.testing.assert_allclose(cam, [(0.5 - 40) / 100, (0.5 - 30) / 100, 1.0], atol=1e-12)
    # and projecting a point on that ray gives (0.5, 0.5) back
    uv, _ = project(K, w2c, (origin + 3.0 * d[0])[None])
    np.testing.assert_allclose(uv[0], [0.5, 0.5], atol=1e-9)


def test_intersect_box_against_hand_values():
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 5.0, 0.0]
    half = np.array([1.0, 0.5, 2.0])
    dirs = np.array([[0.0, 1.0, 0.0],       # straight at the -y face: t = 4.5
                     [0.0, 1.0, 0.39],      # hits the -y face at z = 1.755: t = 4.5
                     [0.0, 1.0, 0.45],      # passes over the top (z = 2 at y = 4.44..)
                     [0.0, -1.0, 0.0],      # away from the box
                     [1.0, 0.0, 0.0]])      # parallel to the -y face, outside
    t = intersect_box(np.zeros(3), dirs, pose, half)
    np.testing.assert_allclose(t[:2], [4.5, 4.5])
    assert np.isinf(t[2:]).all()
    # the same box turned 90 degrees about z: the ray now meets the x-extent face
    rot = np.eye(4)
    rot[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    rot[:3, 3] = pose[:3, 3]
    assert intersect_box(np.zeros(3), dirs[:1], rot, half)[0] == pytest.approx(4.0)
    # shadow-ray form: many origins, one direction
    origins = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    t = intersect_box(origins, np.array([0.0, 1.0, 0.0]), pose, half)
    assert t[0] == pytest.approx(4.5) and np.isinf(t[1])


def test_full_size_frame_has_many_sift_features():
    spec = build_scene("courtyard", frames=3, size=(256, 144))
    r = render_frame(spec, 1)
    gray = cv2.cvtColor(np.round(r.rgb * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    assert len(cv2.SIFT_create().detect(gray, None)) > 150
    # antialiasing: 2x2 supersampling smooths the image (less total variation) but
    # leaves it the same picture (close to the single-sample render on average)
    aliased = render_frame(spec, 1, samples_per_side=1).rgb

    def variation(img):
        return np.abs(np.diff(img, axis=0)).mean() + np.abs(np.diff(img, axis=1)).mean()

    assert variation(r.rgb) < 0.85 * variation(aliased)
    assert np.abs(r.rgb.mean() - aliased.mean()) < 0.01


@pytest.mark.parametrize("name", ["street", "courtyard"])
def test_object_ids_agree_with_the_rendered_masks_and_depth(name):
    """The id map a perfect instance segmenter would give: its movers' pixels are exactly the
    moving mask of a one-sample render (the same centre rays), every mover and the ground
    appear, and each id's pixels lie at that object's depth (the ground plane's ray depth)."""
    from dshgs.synth.render import object_ids

    spec = build_scene(name, frames=6, size=(96, 54))
    n_static = len(spec.planes) + len(spec.static_boxes)
    seen = set()
    for t in (0, 5):
        ids = object_ids(spec, t)
        r = render_frame(spec, t, samples_per_side=1)
        np.testing.assert_array_equal(ids > n_static, r.mask)
        seen |= set(np.unique(ids).tolist())
        # pixels of the ground plane (id 1 when it is the first plane) at its analytic depth
        g = next(i for i, p in enumerate(spec.planes) if p.name == "ground") + 1
        origin, dirs = pixel_rays(spec.K, spec.world_to_camera[t], 96, 54, np.array([[0.5, 0.5]]))
        tg = (spec.planes[g - 1].point - origin) @ spec.planes[g - 1].normal / (dirs @ spec.planes[g - 1].normal)
        on = (ids == g).ravel()
        assert on.sum() > 100
        np.testing.assert_allclose(r.depth.ravel()[on], tg[on], rtol=1e-4)
    assert set(range(n_static + 1, n_static + len(spec.movers) + 1)) <= seen   # every mover seen


def test_focal_sets_the_lens_as_a_multiple_of_the_width():
    """--focal replaces a scene's lens (what eval_focal.py renders the wide-lens cases with):
    K's focal is exactly focal x the width, the camera path is unchanged."""
    own = build_scene("street", frames=3, size=(96, 54))
    for f in (0.6, 0.8):
        spec = build_scene("street", frames=3, size=(96, 54), focal=f)
        assert spec.K[0, 0] == pytest.approx(f * 96, rel=1e-12) and spec.K[1, 1] == spec.K[0, 0]
        np.testing.assert_array_equal(spec.world_to_camera, own.world_to_camera)
    assert own.K[0, 0] == pytest.approx(0.67 * 96, rel=1e-9)   # the street's own wide lens
    with pytest.raises(DshgsError, match="--focal"):
        build_scene("street", frames=3, focal=0.0)
