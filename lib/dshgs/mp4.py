"""H.264 .mp4 files from a list of image files, for the export's videos/ and `dshgs render`.

    info = encode_video(files, out_mp4, fps)   # {"codec": "h264"|"mp4v", "frames", "fps", "size"}

H.264 (libx264, yuv420p, sizes padded to even) is what every browser plays; it goes through
`ffmpeg` on PATH or else the ffmpeg binary the imageio-ffmpeg package ships. Only when
neither runs does OpenCV write MPEG-4 part 2 ("mp4v"), which players like VLC/mpv play but
browsers do not. An RGBA frame is composited over mid grey; frames of another size are
resized to the first one's.

Its own module because both the export (export/videos.py) and the novel views
(novelview/render_path.py) write videos, and the export also renders novel views: with the
encoder in export/, the two packages imported each other.
"""
from __future__ import annotations

import logging
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger("dshgs.mp4")


def _frames_bgr(files: list[Path], size: tuple[int, int] | None = None):
    """BGR uint8 [H,W,3] per file, RGBA over grey, all resized to the first one's size."""
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"{f}: cannot be read as an image")
        if img.dtype != np.uint8:
            img = (img.astype(np.float32) / (65535.0 if img.dtype == np.uint16 else 1.0) * 255).clip(0, 255)
            img = img.astype(np.uint8)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        elif img.shape[2] == 4:
            a = img[..., 3:4].astype(np.float32) / 255
            img = (img[..., :3] * a + 128 * (1 - a) + 0.5).astype(np.uint8)
        if size is None:
            size = (img.shape[1], img.shape[0])
        elif (img.shape[1], img.shape[0]) != size:
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        yield img


def encode_video(files: list[Path], path: Path, fps: float) -> dict:
    """Encode `files` (in order) into `path`; H.264 through ffmpeg when available."""
    first = next(_frames_bgr(files[:1]))
    h, w = first.shape[:2]
    info = {"frames": len(files), "fps": fps, "size": [w, h]}
    ffmpeg = ffmpeg_binary()
    if ffmpeg:
        err = _encode_ffmpeg(ffmpeg, files, path, fps, (w, h))
        if err is None:
            return dict(info, codec="h264")
        log.warning(f"ffmpeg could not write {path.name} ({err}); falling back to OpenCV mp4v")
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for img in _frames_bgr(files, (w, h)):
        writer.write(img)
    writer.release()
    return dict(info, codec="mp4v")


def ffmpeg_binary() -> str | None:
    """`ffmpeg` on PATH, else imageio-ffmpeg's bundled binary, else None."""
    found = shutil.which("ffmpeg")
    if found:
        return found
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # noqa: BLE001 - not installed, or its binary is missing for this platform
        return None


def _encode_ffmpeg(ffmpeg: str, files: list[Path], path: Path, fps: float, size: tuple[int, int]) -> str | None:
    """Raw BGR frames piped into libx264; returns None on success, else the error's tail."""
    w, h = size
    cmd = [ffmpeg, "-hide_banner", "-loglevel", "error", "-y",
           "-f", "rawvideo", "-pix_fmt", "bgr24", "-s", f"{w}x{h}", "-r", f"{fps:g}", "-i", "-",
           # yuv420p halves chroma resolution, so both sides must be even
           "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-c:v", "libx264", "-pix_fmt", "yuv420p",
           "-preset", "veryfast", "-crf", "18", "-movflags", "+faststart", str(path)]
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        for img in _frames_bgr(files, size):
            proc.stdin.write(np.ascontiguousarray(img).tobytes())
        proc.stdin.close()
    except BrokenPipeError:
        pass
    stderr = proc.stderr.read().decode(errors="replace")
    proc.wait()
    if proc.returncode != 0 or not path.is_file() or path.stat().st_size == 0:
        path.unlink(missing_ok=True)
        return (stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
    return None
