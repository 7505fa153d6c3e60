"""An anytime result: a preview of a training stage's outputs, early in the run.

05 and 06 run for minutes; a user should see what they are making within one. Once a run
has trained for `preview_after_s` seconds, the stage writes `preview/` into the folder it is
working in (the store's `.work-<key>/`, the very folder that becomes the artifact):
`preview/<kind>/<frame>.png` for a few frames spread over the clip (05: render; 06: render,
background and the foreground's RGBA) and `preview/preview.json` (stage, step, planned
steps, seconds, Gaussians, the latest PSNR). `dshgs status` lists it while the stage runs.
A resumed run writes it again at its own first `preview_after_s`. When the stage's final
outputs are written the preview is removed: the artifact holds only the final result.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from .. import io

PREVIEW_DIR = "preview"


def preview_frames(n_frames: int, count: int) -> list[int]:
    """`count` positions of 0..n_frames-1, evenly spread, first and last included."""
    if n_frames <= 0 or count <= 0:
        return []
    return sorted({int(round(x)) for x in np.linspace(0, n_frames - 1, min(count, n_frames))})


class Preview:
    """Writes one preview once the training wall passes `after_s` (0 = never)."""

    def __init__(self, out: Path, stage: str, after_s: float, log=None):
        self.dir = Path(out) / PREVIEW_DIR
        self.stage, self.after_s, self.log = stage, float(after_s), log
        self.written = False

    def due(self, wall_s: float) -> bool:
        return self.after_s > 0 and not self.written and wall_s >= self.after_s

    def write(self, images: dict[str, dict[str, np.ndarray]], info: dict) -> Path:
        """images: kind -> {frame name: uint8 [H,W,3|4]}; info: what the run is at. Written to
        a sibling folder first and renamed, so a reader never sees half a preview."""
        tmp = self.dir.with_name(f".{PREVIEW_DIR}.tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        for kind, frames in images.items():
            (tmp / kind).mkdir(parents=True, exist_ok=True)
            for name, img in frames.items():
                write = io.write_rgba if img.ndim == 3 and img.shape[2] == 4 else io.write_image
                write(tmp / kind / f"{name}.png", img)
        io.write_json(tmp / "preview.json", {"stage": self.stage, **info})
        shutil.rmtree(self.dir, ignore_errors=True)
        tmp.rename(self.dir)
        self.written = True
        if self.log:
            self.log.info(f"{self.stage}: preview at step {info.get('step')} ({info.get('seconds', 0):.0f} s): "
                          f"{self.dir}")
        return self.dir

    def remove(self) -> None:
        """The final outputs replace the preview."""
        shutil.rmtree(self.dir, ignore_errors=True)


def read_preview(work: Path) -> dict | None:
    """preview.json of a stage's work folder, or None."""
    f = Path(work) / PREVIEW_DIR / "preview.json"
    try:
        return io.read_json(f)
    except Exception:  # a folder being renamed under us: no preview now
        return None
