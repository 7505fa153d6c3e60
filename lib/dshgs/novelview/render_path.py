"""`dshgs render`: a video of the reconstruction along a camera path, on our rasterizer
(the CPU kernel; gsplat on CUDA).

    frames = render_views(scene, viewmats, times, layer, size)   # uint8 [H,W,3] per pose
    info = render_video(scene, out_mp4, path="spiral", time="all", layer="composite")

Layers, the same maths as stage 06's outputs:
  composite  Eq. 7, I = C_dyn + (1 - A_dyn) I_static (06's render/)
  static     I_static, the static layer over its background colour (06's background/)
  dynamic    the dynamic layer alone, over mid grey (like videos/foreground.mp4)
Times: "all" plays the clip once over the video (frame k of N at t = k / (N - 1); the
input path shows each frame at its own time); a number T is the input frame index
(fractions allowed) at which time stands still.
Size: the vertical field of view of the input camera is kept and square pixels stay
square: a wider image shows more of the scene to the sides.
"""
from __future__ import annotations

import logging
import tempfile
import time as _time
from pathlib import Path

import numpy as np
import torch

from .. import io
from ..errors import DshgsError
from ..mp4 import encode_video
from .paths import camera_path
from .hybrid_scene import HybridScene

log = logging.getLogger("dshgs.render")
LAYERS = ("composite", "static", "dynamic")
GREY = 0.5


def parse_size(text: str | None, scene: HybridScene) -> tuple[int, int]:
    if not text:
        return scene.width, scene.height
    try:
        w, h = (int(v) for v in text.lower().split("x"))
        assert w > 0 and h > 0
    except (ValueError, AssertionError):
        raise DshgsError(f"--size {text!r}: expected WxH with positive integers, e.g. 640x360") from None
    return w, h


def intrinsics(scene: HybridScene, width: int, height: int) -> torch.Tensor:
    """K for width x height: focal lengths scaled by height / input height (vertical FOV
    kept), principal point at the same relative place."""
    K = scene.K.clone().double()
    s = height / scene.height
    K[0, 0] *= s
    K[1, 1] *= s
    K[0, 2] *= width / scene.width
    K[1, 2] *= s
    return K.float()


def parse_times(spec: str, scene: HybridScene, n: int, path: str) -> list[float]:
    """Normalised time of each of the n poses (see the module docstring)."""
    if spec == "all":
        if path == "input":
            return [float(t) for t in scene.times]
        return [scene.time_of(k * (scene.n_frames - 1) / max(n - 1, 1)) for k in range(n)]
    try:
        frame = float(spec)
    except ValueError:
        raise DshgsError(f"--time {spec!r}: use all or an input frame index (0..{scene.n_frames - 1})") from None
    if not 0 <= frame <= scene.n_frames - 1:
        raise DshgsError(f"--time {spec}: outside the clip's frames 0..{scene.n_frames - 1}")
    return [scene.time_of(frame)] * n


@torch.no_grad()
def render_views(scene: HybridScene, viewmats, times: list[float], layer: str = "composite",
                 size: tuple[int, int] | None = None, backend: str = "auto"):
    """Yield uint8 [H,W,3] RGB per pose (viewmats [N,4,4] normalised world_to_camera)."""
    from ..gaussians4d.render import composite, premultiplied, render_dynamic, render_static

    if layer not in LAYERS:
        raise DshgsError(f"--layer {layer!r}: use one of {', '.join(LAYERS)}")
    w, h = size or (scene.width, scene.height)
    K = intrinsics(scene, w, h) if (w, h) != (scene.width, scene.height) else scene.K
    bg = scene.background.reshape(1, 1, 3).float()
    covars = scene.static.covars if layer in ("composite", "static") and len(scene.static) else None
    for V, t in zip(torch.as_tensor(np.asarray(viewmats), dtype=torch.float32), times):
        if layer in ("composite", "static"):
            r = render_static(scene.static, V, K, w, h, backend, covars=covars)
            img = (r["color"] + (1 - r["alpha"]) * bg).clamp(0, 1)
        else:
            img = torch.full((h, w, 3), GREY)
        if layer in ("composite", "dynamic") and scene.dynamic is not None:
            d = render_dynamic(scene.dynamic, float(t), V, K, w, h, backend)
            img = composite(*premultiplied(d["color"], d["alpha"]), img).clamp(0, 1)
        yield (img.cpu().numpy() * 255.0 + 0.5).astype(np.uint8)


def render_video(scene: HybridScene, out: Path, path: str = "spiral", time: str = "all",
                 layer: str = "composite", size: str | None = None, frames: int | None = None,
                 fps: float | None = None, progress=None) -> dict:
    """Render `out` (.mp4); returns the encoder's info plus the path, layer and timing."""
    out = Path(out)
    if out.suffix.lower() != ".mp4":
        raise DshgsError(f"--out {out}: give a .mp4 file name")
    n = int(frames) if frames else scene.n_frames
    if n < 1:
        raise DshgsError(f"--frames {frames}: must be at least 1")
    points = scene.static.means.numpy()
    poses = camera_path(path, scene.viewmats.numpy(), scene.registered.numpy(), points, n)
    times = parse_times(time, scene, len(poses), path)
    wh = parse_size(size, scene)
    t0 = _time.perf_counter()
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".dshgs-render-", dir=out.parent) as tmp:
        files = []
        views = render_views(scene, poses, times, layer, wh)
        for k, img in enumerate(progress(views, total=len(poses), desc="render") if progress else views):
            files.append(Path(tmp) / f"{k:05d}.png")
            io.write_image(files[-1], img)
        render_s = _time.perf_counter() - t0
        with io.atomic_write(out) as part:
            info = encode_video(files, Path(part), fps or scene.fps)
    return dict(info, path=path, layer=layer, time=time, render_seconds=round(render_s, 2),
                out=str(out))
