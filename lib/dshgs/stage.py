"""What a stage sees while it runs: the `Context` handed to `stage.run(ctx)`.

A stage folder `stages/NN_name/stage.py` declares, at module level:

    VERSION = 1                    # bump only when outputs change meaning with no code change
    INPUTS = ["source", "01_sam2"] # upstream artifacts it reads (must match pipeline.yaml `needs`)
    OUTPUTS = ["masks/", "instances.json"]   # what it writes, relative to its artifact dir
    CONFIG = MasksConfig                 # the area's typed config: defaults, docs, ranges, rules
    PARAMS = defaults(CONFIG)            # every param and its default (the runner's type schema)

    def check_params(params) -> None: check(CONFIG, params, "01_sam2")   # DshgsError naming the param
    def key_params(params) -> dict: ...  # optional: what the params leave open, keyed too (auto's backend)
    def run(ctx: Context) -> dict:       # writes into ctx.out, returns small counts for the manifest
        from dshgs.masks.run import run  # heavy imports inside run()
        return ctx.call(run, CONFIG)

The one contract between a stage and the library: every area's entry point is
`<area>/run.py: run(inputs, out, cfg, ctx) -> dict`, where `inputs` are the upstream
artifact folders by stage name (read through dshgs.artifacts), `out` the folder to write,
`cfg` the area's typed config and `ctx` this Context (log, progress, device, checkpoint).
`ctx.call` builds `cfg` from the resolved params and records it as `params.json` in the
artifact, so a later stage reads the params a stage ran with, never its defaults.

Import heavy libraries (torch, pycolmap, ...) inside `run`: every CLI command loads every
stage module, and that must stay cheap.

The runner hashes the code the stage runs (stage.py and every dshgs module it imports:
pipeline/codehash.py), VERSION, the resolved params and the input keys
into the cache key, runs `run` in a temporary work folder and renames it into place
only when it returns.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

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
    stage: str = ""  # "NN_name", for error messages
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
        from .artifacts import frames

        return frames(self.source_dir)

    @property
    def camera(self) -> dict:
        """The source's `camera.json`: width, height, fps, K [3,3] (K_source says whether it
        is known or a guess), and `world_to_camera` [T][4][4] when the source has poses
        (e.g. Waymo ego poses), else None. Ground truth is never here."""
        from .artifacts import camera

        return camera(self.source_dir)

    def call(self, entry: Callable, config_cls: type) -> dict:
        """The one contract: `entry(inputs, out, cfg, ctx)` with `cfg` the typed config of the
        resolved params (checked: a caller other than the runner gets the same one-line
        errors), recorded first as out/params.json (dshgs.artifacts.stage_params)."""
        from .artifacts import write_params
        from .params import check, from_params

        cfg = from_params(config_cls, self.params)
        check(config_cls, self.params, self.stage or config_cls.__name__)
        write_params(self.out, cfg)
        return entry(self.inputs, self.out, cfg, self)

    def progress(self, iterable: Iterable, total: int | None = None, desc: str | None = None):
        """A tqdm bar on a terminal; off one, a log line at least every 30 s or 10 % (dshgs.progress)."""
        if not self.show_progress:
            from .progress import LogProgress

            return LogProgress(iterable, total=total, desc=desc, log=self.log)
        from tqdm.auto import tqdm

        return tqdm(iterable, total=total, desc=desc, disable=not self.show_progress,
                    dynamic_ncols=True, leave=False)
