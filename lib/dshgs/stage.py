"""What a stage sees while it runs: the `Context` handed to `stage.run(ctx)`.

A stage folder `stages/NN_name/stage.py` declares, at module level:

    VERSION = 1                    # bump only when outputs change meaning with no code change
    INPUTS = ["source", "01_sam2"] # upstream artifacts it reads (must match pipeline.yaml `needs`)
    OUTPUTS = ["masks/", "instances.json"]   # what it writes, relative to its artifact dir
    PARAMS = {"backend": "auto", "max_side": 480}   # every param and its default (type schema)

    def run(ctx: Context) -> dict: ...   # writes into ctx.out, returns small counts for the manifest
    def check_params(params) -> None: ...  # optional: ranges/combinations, raise DshgsError

Import heavy libraries (torch, pycolmap, ...) inside `run`: every CLI command loads every
stage module, and that must stay cheap.

The runner hashes the code the stage runs (stage.py and every dshgs module it imports:
pipeline/codehash.py), VERSION, the resolved params and the input keys
into the cache key, runs `run` in a temporary work folder and renames it into place
only when it returns.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from .errors import DshgsError


@dataclass
class Context:
    """Everything a stage may touch.

    out:     the (empty, temporary) artifact folder to write into.
    inputs:  upstream artifact folders by stage name ("source", "01_sam2", ...).
    params:  this stage's resolved params (defaults <- pipeline.yaml <- profile <- --set).
    device:  "cpu" or "cuda".
    """

    out: Path
    inputs: dict[str, Path]
    params: dict[str, Any]
    dataset: str = "scene"
    device: str = "cpu"
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("dshgs.stage"))
    checkpoint: Any = None  # dshgs.store.Checkpoint, set by the runner
    show_progress: bool = True

    # -- the ingested source (artifact of the "source" step) ---------------------------
    @property
    def source_dir(self) -> Path:
        if "source" not in self.inputs:
            raise DshgsError("this stage reads frames but does not list 'source' in INPUTS")
        return self.inputs["source"]

    @property
    def frames(self) -> list[Path]:
        """RGB 8-bit PNG frames of the ingested source, in order."""
        return sorted((self.source_dir / "frames").glob("*.png"))

    @property
    def camera(self) -> dict:
        """The source's `camera.json`: width, height, fps, K [3,3] (K_source says whether it
        is known or a guess), and `world_to_camera` [T][4][4] when the source has poses
        (e.g. Waymo ego poses), else None. Ground truth is never here."""
        return json.loads((self.source_dir / "camera.json").read_text())

    def progress(self, iterable: Iterable, total: int | None = None, desc: str | None = None):
        """A tqdm bar on a terminal; off one, a log line at least every 30 s or 10 % (dshgs.progress)."""
        if not self.show_progress:
            from .progress import LogProgress

            return LogProgress(iterable, total=total, desc=desc, log=self.log)
        from tqdm.auto import tqdm

        return tqdm(iterable, total=total, desc=desc, disable=not self.show_progress,
                    dynamic_ncols=True, leave=False)
