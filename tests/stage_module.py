"""Load a stage's `stage.py` the way the runner does (by path: the folder names start with digits)."""
from pathlib import Path

from dshgs.pipeline.loader import load_stage

STAGES = Path(__file__).resolve().parents[1] / "stages"


def stage_module(name: str):
    """The module object of `stages/<name>/stage.py` (its PARAMS, run, check_params, ...)."""
    return load_stage(STAGES / name).module
