"""videos/*.mp4 of an export: input, render, background, foreground, and two short
novel-view clips along a spiral around the input cameras (novel_composite: the full
scene with the clip playing; novel_background: the static layer alone).

The encoding is dshgs.mp4's: H.264 where an ffmpeg runs (else OpenCV's mp4v), the RGBA
foreground composited over mid grey.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ..mp4 import encode_video
from .locate import list_images

log = logging.getLogger("dshgs.export")
VIDEOS = {"input": None, "render": "render", "background": "background", "foreground": "foreground"}
DEFAULT_FPS = 10.0


NOVEL_VIEWS = {"novel_composite": "composite", "novel_background": "static"}
NOVEL_FRAMES = (16, 48)  # a clip of 2 x the input frames, within these bounds


def write_novel_views(p, store, out: Path, missing: dict) -> dict:
    """out/videos/novel_*.mp4 (see the module docstring) when 05 has run; {name: info}.
    Best effort: a failure is logged and listed in `missing`."""
    from ..errors import DshgsError
    from ..novelview.hybrid_scene import load_hybrid
    from ..novelview.render_path import render_video

    try:
        scene = load_hybrid(p, store)
    except DshgsError as e:
        missing["videos/novel_*.mp4"] = str(e)
        return {}
    n = int(np.clip(2 * scene.n_frames, *NOVEL_FRAMES))
    written = {}
    for name, layer in NOVEL_VIEWS.items():
        try:
            info = render_video(scene, out / "videos" / f"{name}.mp4", path="spiral", layer=layer, frames=n)
        except Exception as e:  # noqa: BLE001 - the clips must not cost the export
            log.warning(f"export: videos/{name}.mp4 could not be rendered: {type(e).__name__}: {e}")
            missing[f"videos/{name}.mp4"] = f"could not be rendered: {type(e).__name__}: {e}"
            continue
        written[name] = {k: info[k] for k in ("codec", "frames", "fps", "size", "path", "layer")}
    return written


def write_videos(out: Path, source: Path | None, exported: dict) -> dict:
    """Write out/videos/NAME.mp4 for each of VIDEOS whose frames exist.

    source: the ingested source artifact (frames/, camera.json: fps), or None.
    Returns {name: {"codec": "h264"|"mp4v", "frames": n, "fps": f, "size": [w, h]}}.
    """
    folders = {"input": source / "frames" if source else None}
    for name, item in VIDEOS.items():
        if item:
            folders[name] = out / item if item in exported else None
    fps = DEFAULT_FPS
    if source and (source / "camera.json").is_file():
        try:
            fps = float(json.loads((source / "camera.json").read_text()).get("fps") or DEFAULT_FPS)
        except (OSError, ValueError, TypeError):
            pass
    written = {}
    for name, folder in folders.items():
        files = list_images(folder)
        if not files:
            continue
        (out / "videos").mkdir(exist_ok=True)
        written[name] = encode_video(files, out / "videos" / f"{name}.mp4", fps)
    return written
