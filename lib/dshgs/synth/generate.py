"""Write a synthetic scene in the scene folder layout, with exact ground truth.

```
OUT/frames/00000.png      RGB 8-bit
OUT/masks/00000.png       0/255: a moving object is seen by at least one supersample
OUT/background/00000.png  the same camera without the moving objects and their shadows
OUT/shadows/00000.png     0/255: a moving object's shadow darkens the static scene there
                          (outside masks | shadows, frames == background exactly)
OUT/depth/00000.npy       float32 [H,W], metric z-depth of the frame at pixel centres (+inf: the sky)
OUT/cameras.json          {"width","height","fps","K","frames":[{"file","world_to_camera"}]}
                          OpenCV axes, COLMAP pixel convention (README "Data layouts")
OUT/scene.json            generator, scene, seed, light, primitives and per-frame
                          object_to_world of every box (see `scene_description`)
```
The scene is built in a temporary folder next to OUT and renamed into place at the
end, so an interrupted run never leaves a folder that looks complete.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from ..errors import DshgsError
from .render import FrameRender, render_frame
from .scenes import SceneSpec, build_scene

GENERATOR = "dshgs.synth"
FORMAT_VERSION = 1


def generate(scene: str, out: Path, frames: int = 40, size: tuple[int, int] = (256, 144),
             seed: int = 0, samples_per_side: int = 2, progress: bool | None = None,
             focal: float | None = None) -> Path:
    """Render scene `scene` (one of SCENES) into folder `out`; return `out`.

    size is (width, height) in pixels. `out` must not exist, be empty, or hold an
    earlier `dshgs synth` output of the same scene (which is replaced). progress:
    show a progress bar (None: only on a terminal). focal: the lens, x the width (None:
    the scene's own; see build_scene).
    """
    out = Path(out)
    spec = build_scene(scene, frames=frames, size=size, seed=seed, focal=focal)
    _check_target(out, scene)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.synth-", dir=out.parent))
    os.chmod(work, 0o755)  # mkdtemp makes it private; the scene is an ordinary folder
    try:
        _write(spec, work, samples_per_side, progress)
        _replace(work, out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return out


def scene_description(spec: SceneSpec) -> dict:
    """The scene.json content: what was rendered, in world coordinates (z up, metres).

    boxes: {"name", "moving", "half_extents" [3], "object_to_world": [F or 1][4][4],
    "texture", and for a deforming box "half_extents_per_frame" [F][3]}; planes: {"name", "point", "normal", "u_axis", "v_axis", "texture", "z_max"
    (a wall's height; null: infinite)}; sky: RGB [3] of a ray that hits nothing, or null;
    light_direction: unit vector towards the light; radiance = albedo * (ambient +
    diffuse * max(n . light, 0) * lit), averaged over samples_per_side**2 supersamples.
    """
    def box(b):
        d = {"name": b.name, "moving": b.moving, "half_extents": b.half.tolist(),
             "object_to_world": b.poses.tolist(), "texture": b.texture.describe()}
        if b.halves is not None:
            d["half_extents_per_frame"] = b.halves.tolist()
        return d
    return {
        "generator": GENERATOR, "format_version": FORMAT_VERSION, "scene": spec.name,
        "seed": spec.seed, "frames": spec.frames, "width": spec.width,
        "height": spec.height, "world_up": [0.0, 0.0, 1.0],
        "light_direction": spec.light.tolist(), "ambient": spec.ambient,
        "diffuse": spec.diffuse,
        "planes": [{"name": p.name, "point": p.point.tolist(), "normal": p.normal.tolist(),
                    "u_axis": p.u_axis.tolist(), "v_axis": p.v_axis.tolist(),
                    "texture": p.texture.describe(),
                    "z_max": None if p.z_max == float("inf") else float(p.z_max)} for p in spec.planes],
        "boxes": [box(b) for b in [*spec.static_boxes, *spec.movers]],
        "sky": None if spec.sky is None else spec.sky.tolist(),
    }


def _check_target(out: Path, scene: str) -> None:
    if not out.exists():
        return
    if not out.is_dir():
        raise DshgsError(f"synth: {out} is a file; pass --out a folder path")
    if not any(out.iterdir()):
        return
    meta = out / "scene.json"
    try:
        old = json.loads(meta.read_text())
    except (OSError, ValueError):
        old = None
    if not isinstance(old, dict) or old.get("generator") != GENERATOR:
        raise DshgsError(f"synth: {out} is not empty and not a dshgs synth output; "
                         "pass an empty or new --out folder")
    if old.get("scene") != scene:
        raise DshgsError(f"synth: {out} holds synth scene {old.get('scene')!r}, not "
                         f"{scene!r}; remove it or pass another --out folder")


def _write(spec: SceneSpec, work: Path, samples_per_side: int, progress: bool | None
           ) -> None:
    from tqdm import tqdm

    for sub in ("frames", "masks", "background", "shadows", "depth"):
        (work / sub).mkdir()
    records = []
    for i in tqdm(range(spec.frames), desc=f"synth {spec.name}", unit="frame",
                  disable=None if progress is None else not progress):
        r: FrameRender = render_frame(spec, i, samples_per_side)
        name = f"{i:05d}"
        _write_png(work / "frames" / f"{name}.png", _to_uint8(r.rgb))
        _write_png(work / "background" / f"{name}.png", _to_uint8(r.background))
        _write_png(work / "masks" / f"{name}.png", r.mask.astype(np.uint8) * 255)
        _write_png(work / "shadows" / f"{name}.png", r.shadow.astype(np.uint8) * 255)
        np.save(work / "depth" / f"{name}.npy", r.depth)
        records.append({"file": f"frames/{name}.png",
                        "world_to_camera": spec.world_to_camera[i].tolist()})
    cameras = {"width": spec.width, "height": spec.height, "fps": spec.fps,
               "K": spec.K.tolist(), "frames": records}
    (work / "cameras.json").write_text(json.dumps(cameras, indent=1))
    # scene.json last: its presence marks a complete synth output (see _check_target)
    (work / "scene.json").write_text(json.dumps(scene_description(spec), indent=1))


def _to_uint8(img: np.ndarray) -> np.ndarray:
    """float [H,W,3] in [0,1] -> uint8, rounding to nearest."""
    return np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)


def _write_png(path: Path, img: np.ndarray) -> None:
    if img.ndim == 3:
        img = img[:, :, ::-1]  # RGB -> OpenCV's BGR
    if not cv2.imwrite(str(path), img):
        raise DshgsError(f"synth: could not write {path}; check the --out folder is writable")


def _replace(work: Path, out: Path) -> None:
    """Move `work` to `out`, replacing an existing (checked) `out`."""
    if out.exists():
        trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.rename(out, trash / "old")
        os.rename(work, out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.rename(work, out)
