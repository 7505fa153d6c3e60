"""A video file decoded with OpenCV (cv2.VideoCapture, FFmpeg backend).

The frame count is established by decoding headers of every frame once at open
(CAP_PROP_FRAME_COUNT is an estimate for many containers). Frames are then read
sequentially; seeking backwards reopens the file, because frame-accurate seeking is
not reliable across codecs.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import DshgsError
from ..io import check_declared_size
from .base import Source, SourceOptions, select

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv")


def is_video(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in VIDEO_EXTENSIONS


class VideoSource(Source):
    kind = "video"

    def __init__(self, root: Path, options: SourceOptions):
        super().__init__(root, options)
        cap = self._open()
        # The size the container declares is checked before the first frame is decoded
        # (FFmpeg would allocate it); the decoded size is checked again below.
        declared = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if declared != (0, 0):
            self._check_size(cap, declared)
        declared_count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        n = 0
        size = None
        while cap.grab():
            if size is None:
                ok, frame = cap.retrieve()
                if ok:
                    size = (frame.shape[1], frame.shape[0])
                    self._check_size(cap, size)
            n += 1
        fps = cap.get(cv2.CAP_PROP_FPS)
        cap.release()
        if n == 0 or size is None:
            raise DshgsError(f"video {self.root} has 0 decodable frames; check the file "
                             "or convert it (e.g. ffmpeg -i IN -c:v libx264 OUT.mp4)")
        if 0 < n < declared_count:  # decoding stopped early: name what is left out
            self._skip(self.root, [{"file": f"{self.root.name} frames {n}..{declared_count - 1}",
                                    "reason": f"could not be decoded (the container declares "
                                              f"{declared_count} frames, {n} decode); re-encode the "
                                              "video to keep them"}])
        self._raw = select(n, options, self.root)
        self.frame_names = [f"{r:05d}" for r in self._raw]
        self._set_native_size(size)
        self.fps = float(fps) / options.stride if fps and fps > 0 else None
        self._cap = None
        self._next = 0  # raw index of the frame the open capture would decode next

    def _check_size(self, cap: cv2.VideoCapture, size: tuple[int, int]) -> None:
        try:
            check_declared_size(*size, self.root, what="video")
        except DshgsError:
            cap.release()
            raise

    def _open(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.root))
        if not cap.isOpened():
            raise DshgsError(f"OpenCV cannot open {self.root} as a video; convert it "
                             "(e.g. ffmpeg -i IN -c:v libx264 OUT.mp4) or use a folder of frames")
        return cap

    def read_frame(self, i: int) -> np.ndarray:
        self._check_index(i)
        raw = self._raw[i]
        if self._cap is None or raw < self._next:
            if self._cap is not None:
                self._cap.release()
            self._cap, self._next = self._open(), 0
        while self._next < raw:
            if not self._cap.grab():
                break
            self._next += 1
        ok, frame = self._cap.read() if self._next == raw else (False, None)
        if not ok:
            raise DshgsError(f"video {self.root}: frame {raw} could not be decoded; "
                             "the file may be truncated, re-encode it")
        self._next += 1
        return self._finish(np.ascontiguousarray(frame[:, :, ::-1]), self.root)

    def files_for_hash(self) -> list[Path]:
        return [self.root]

    def __del__(self):
        if getattr(self, "_cap", None) is not None:
            self._cap.release()
