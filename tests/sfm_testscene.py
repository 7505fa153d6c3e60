"""A tiny ray-cast scene for the SfM tests: a textured room and one textured moving box.

`make_scene(root, motion, frames, size, seed)` writes

    root/scene/frames/00000.png ...   RGB 8-bit renders
    root/scene/masks/00000.png ...    ground-truth dynamic mask (0/255): pixels the box covers
    root/scene/cameras.json           ground truth (scene layout: OpenCV world_to_camera, COLMAP K)
    root/source/frames -> the same frames, root/source/camera.json (what stage 04 reads)

and returns (source_dir, scene_dir). `make_source(scene, src)` makes a stage-04 source
folder for any scene folder (e.g. a dshgs.synth one). `motion` is "orbit" (translation with parallax),
"fixed" (camera never moves) or "rotate" (pure rotation about the camera centre).
It exists so the tests do not depend on `dshgs.synth`, and because no synth scene
rotates in place.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

# Planes of the room: (point on plane, normal, in-plane axis u, in-plane axis v, half extents).
# OpenCV-like world: y down, the camera starts near the origin looking along +z.
_PLANES = [
    ((0.0, 1.2, 4.0), (0, -1, 0), (1, 0, 0), (0, 0, 1), (8.0, 8.0)),   # floor
    ((0.0, 0.0, 8.0), (0, 0, -1), (1, 0, 0), (0, 1, 0), (8.0, 8.0)),   # back wall
    ((-4.0, 0.0, 4.0), (1, 0, 0), (0, 0, 1), (0, 1, 0), (8.0, 8.0)),   # left wall
    ((4.0, 0.0, 4.0), (-1, 0, 0), (0, 0, 1), (0, 1, 0), (8.0, 8.0)),   # right wall
    ((0.0, -3.0, 4.0), (0, 1, 0), (1, 0, 0), (0, 0, 1), (8.0, 8.0)),   # ceiling
    ((0.0, 0.0, -4.0), (0, 0, 1), (1, 0, 0), (0, 1, 0), (8.0, 8.0)),   # wall behind
]
_TEX = 1024            # texture side in texels
_TEX_PER_UNIT = 96.0   # texels per world unit on the walls


def _texture(rng: np.random.Generator) -> np.ndarray:
    """[T,T,3] float32 in [0,1]: multi-octave colour noise plus random discs (SIFT likes blobs)."""
    tex = np.zeros((_TEX, _TEX, 3), np.float32)
    for cells, weight in ((8, 0.35), (32, 0.3), (128, 0.2), (512, 0.15)):
        noise = rng.random((cells, cells, 3)).astype(np.float32)
        tex += weight * cv2.resize(noise, (_TEX, _TEX), interpolation=cv2.INTER_CUBIC)
    canvas = (np.clip(tex, 0, 1) * 255).astype(np.uint8)
    for _ in range(900):
        c = tuple(int(v) for v in rng.integers(0, _TEX, 2))
        r = int(rng.integers(3, 14))
        colour = tuple(int(v) for v in rng.integers(0, 256, 3))
        cv2.circle(canvas, c, r, colour, -1, lineType=cv2.LINE_AA)
    return canvas.astype(np.float32) / 255.0


def _sample(tex: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup with wrap-around; u, v in texels (any shape) -> [..., 3]."""
    u = np.mod(u - 0.5, _TEX)
    v = np.mod(v - 0.5, _TEX)
    x0, y0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fx, fy = (u - x0)[..., None], (v - y0)[..., None]
    x1, y1 = (x0 + 1) % _TEX, (y0 + 1) % _TEX
    x0, y0 = x0 % _TEX, y0 % _TEX
    top = tex[y0, x0] * (1 - fx) + tex[y0, x1] * fx
    bottom = tex[y1, x0] * (1 - fx) + tex[y1, x1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """world_to_camera [4,4] (OpenCV axes) for a camera at `centre` looking at `target`, y down."""
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])          # rows: camera axes in world coordinates
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ centre
    return T


def _poses(motion: str, n: int) -> list[np.ndarray]:
    s = np.linspace(0.0, 1.0, n)
    poses = []
    for t in s:
        if motion == "orbit":
            centre = np.array([-1.2 + 2.4 * t, -0.2 + 0.3 * np.sin(np.pi * t), 0.4 * np.sin(2 * np.pi * t)])
            target = np.array([0.3 * np.cos(np.pi * t), 0.2, 5.0])
        elif motion == "fixed":
            centre, target = np.array([0.1, -0.2, 0.3]), np.array([0.2, 0.1, 5.0])
        elif motion == "rotate":
            angle = np.deg2rad(-20.0 + 40.0 * t)
            centre = np.array([0.1, -0.2, 0.3])
            target = centre + np.array([np.sin(angle), 0.15 * np.sin(2 * angle), np.cos(angle)])
        else:
            raise ValueError(motion)
        poses.append(_look_at(centre, target))
    return poses


def _box_hit(orig: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Slab test: ray parameter of the first hit [N] (inf when missed) and the hit point [N,3]."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - orig) / dirs
        t2 = (hi - orig) / dirs
    tnear = np.nanmax(np.minimum(t1, t2), axis=1)
    tfar = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tfar >= tnear) & (tnear > 1e-6)
    t = np.where(hit, tnear, np.inf)
    return t


def render(world_to_camera: np.ndarray, K: np.ndarray, size: tuple[int, int], textures: list[np.ndarray],
           box_centre: np.ndarray | None, box_half: float, supersample: int = 2):
    """RGB float32 [H,W,3] and box coverage [H,W] in [0,1] for one camera (COLMAP pixel convention)."""
    W, H = size
    s = supersample
    Ks = np.diag([s, s, 1.0]) @ K
    us, vs = np.meshgrid(np.arange(W * s) + 0.5, np.arange(H * s) + 0.5)
    pix = np.stack([us, vs, np.ones_like(us)], -1).reshape(-1, 3)
    R, tvec = world_to_camera[:3, :3], world_to_camera[:3, 3]
    dirs = (pix @ np.linalg.inv(Ks).T) @ R          # camera rays rotated into the world
    orig = np.broadcast_to(-R.T @ tvec, dirs.shape)
    best_t = np.full(len(dirs), np.inf)
    colour = np.zeros((len(dirs), 3), np.float32)
    for k, (p0, n, ax_u, ax_v, _) in enumerate(_PLANES):
        p0, n, ax_u, ax_v = (np.asarray(a, float) for a in (p0, n, ax_u, ax_v))
        denom = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((p0 - orig) @ n) / denom
        ok = (t > 1e-6) & (t < best_t)
        if not ok.any():
            continue
        X = orig[ok] + t[ok, None] * dirs[ok]
        u = (X - p0) @ ax_u * _TEX_PER_UNIT
        v = (X - p0) @ ax_v * _TEX_PER_UNIT
        colour[ok] = _sample(textures[k % (len(textures) - 1)], u, v)
        best_t[ok] = t[ok]
    covered = np.zeros(len(dirs), np.float32)
    if box_centre is not None:
        lo, hi = box_centre - box_half, box_centre + box_half
        t = _box_hit(orig, dirs, lo, hi)
        ok = t < best_t
        if ok.any():
            X = orig[ok] + t[ok, None] * dirs[ok] - lo
            # Texture each face by its two in-face coordinates (the third is 0 or 2*half).
            face_axis = np.argmin(np.minimum(np.abs(X), np.abs(X - 2 * box_half)), axis=1)
            uv = np.where(face_axis[:, None] == 0, X[:, [1, 2]], np.where(face_axis[:, None] == 1, X[:, [0, 2]], X[:, [0, 1]]))
            colour[ok] = _sample(textures[-1], uv[:, 0] * 300 + face_axis * 333, uv[:, 1] * 300)
            covered[ok] = 1.0
    img = colour.reshape(H * s, W * s, 3)
    cov = covered.reshape(H * s, W * s)
    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    cov = cv2.resize(cov, (W, H), interpolation=cv2.INTER_AREA)
    return img, cov


def make_scene(root: Path, motion: str = "orbit", frames: int = 16, size: tuple[int, int] = (256, 144),
               seed: int = 0, moving_box: bool = True, K_source: str = "source"):
    """Render the scene into root/scene and a stage-04 source folder into root/source."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    textures = [_texture(rng) for _ in range(4)]
    W, H = size
    K = np.array([[0.8 * W, 0, W / 2], [0, 0.8 * W, H / 2], [0, 0, 1.0]])
    scene, source = root / "scene", root / "source"
    for d in (scene / "frames", scene / "masks", source):
        d.mkdir(parents=True, exist_ok=True)
    poses = _poses(motion, frames)
    records = []
    for i, T in enumerate(poses):
        t = i / max(frames - 1, 1)
        centre = np.array([-1.0 + 2.0 * t, 0.75, 3.2 + 0.5 * t]) if moving_box else None
        img, cov = render(T, K, size, textures, centre, 0.45)
        name = f"{i:05d}.png"
        cv2.imwrite(str(scene / "frames" / name), cv2.cvtColor((img * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(scene / "masks" / name), np.where(cov > 0, 255, 0).astype(np.uint8))
        records.append({"file": f"frames/{name}", "world_to_camera": T.tolist()})
    gt = {"width": W, "height": H, "fps": 10, "K": K.tolist(), "frames": records}
    (scene / "cameras.json").write_text(json.dumps(gt))
    link = source / "frames"
    if not link.exists():
        link.symlink_to(scene / "frames", target_is_directory=True)
    K_written = K if K_source == "source" else np.array([[1.2 * W, 0, W / 2], [0, 1.2 * W, H / 2], [0, 0, 1.0]])
    cam = {"width": W, "height": H, "fps": 10, "K": K_written.tolist(), "K_source": K_source,
           "world_to_camera": None}
    (source / "camera.json").write_text(json.dumps(cam))
    return source, scene


def make_source(scene: Path, src: Path, K_source: str = "guess", poses: bool = False) -> Path:
    """A stage-04 source folder for a scene folder: its frames (symlinked), and a camera.json
    with the pipeline's guessed K (f = 1.2 * the longer side) or, for K_source "source", the
    true K; the ground-truth poses only when `poses` (a source with known cameras)."""
    gt = json.loads((scene / "cameras.json").read_text())
    W, H = gt["width"], gt["height"]
    f = 1.2 * max(W, H)
    K = gt["K"] if K_source == "source" else [[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]]
    (src / "frames").mkdir(parents=True)
    for p in sorted((scene / "frames").glob("*.png")):
        (src / "frames" / p.name).symlink_to(p)
    cam = {"width": W, "height": H, "fps": gt["fps"], "K": K, "K_source": K_source,
           "world_to_camera": [fr["world_to_camera"] for fr in gt["frames"]] if poses else None}
    (src / "camera.json").write_text(json.dumps(cam))
    return src
