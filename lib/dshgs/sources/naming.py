"""The store name of a SOURCE path given without --name, and the check that two different
sources do not end up under one name.

    libby.mp4          -> libby        (a video's extension is dropped)
    data/dog/          -> dog
    my clip (1).MOV    -> my-clip-1

Old spelling: runs made before the extension was dropped live under `libby.mp4/`; while
the store has that folder and no `libby/`, the old name is kept so those artifacts stay
cached.
"""
from __future__ import annotations

import logging
import re
from pathlib import Path

from ..errors import DshgsError
from .video_file import VIDEO_EXTENSIONS

log = logging.getLogger("dshgs.source")


def _clean(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip("-.") or "scene"


def default_dataset_name(path, store_root=None) -> str:
    """The store name for SOURCE `path` (see the module docstring)."""
    path = Path(path).expanduser().resolve()
    old = _clean(path.name)
    if path.suffix.lower() not in VIDEO_EXTENSIONS or path.is_dir():
        return old
    new = _clean(path.stem)
    if store_root is not None and (Path(store_root) / old).is_dir() and not (Path(store_root) / new).is_dir():
        log.info(f"{path}: using the old store name {old!r} (its artifacts are there); "
                 f"pass --name {new} to start under the new one")
        return old
    return new


def check_same_source(name: str, path, latest: dict | None, named: bool) -> None:
    """Refuse to run SOURCE `path` under a store name (`name`, not given with --name) whose
    last run (`latest`, the store's latest.json record) came from a different source: both
    would share one folder and `dshgs status/export NAME` would mix them up."""
    if named or not latest or not isinstance(latest.get("source"), str):
        return
    here = Path(path).expanduser().resolve()
    there = Path(latest["source"])
    if here != there:
        raise DshgsError(f"SOURCE {here} maps to the store name {name!r}, which already holds runs of "
                         f"{there}; pass --name NAME to keep them apart (e.g. --name {_clean(here.parent.name)}-{name})")
