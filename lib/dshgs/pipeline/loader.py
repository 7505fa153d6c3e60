"""Load a stage folder's `stage.py` by path (folder names start with digits, so they are
not importable as modules) and hash the code it runs (`codehash.py`)."""
from __future__ import annotations

import hashlib
import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, Callable

from ..errors import DshgsError
from .codehash import code_digest, code_files


@dataclass
class StageModule:
    name: str
    folder: Path
    version: int
    inputs: list[str]
    outputs: list[str]
    params: dict[str, Any]
    run: Callable
    code_hash: str  # code_digest(code_files): the stage folder's sources and every dshgs file they run
    module: ModuleType
    checkpoint_every: int = 0
    check_params: Callable | None = None  # optional `check_params(params)`: ranges, raises DshgsError
    key_params: Callable | None = None  # optional `key_params(params) -> dict`: what the params leave open
    code_files: dict[str, str] | None = None  # {label: sha256} behind code_hash (names what changed)


def load_stage(folder: Path) -> StageModule:
    folder = Path(folder)
    file = folder / "stage.py"
    mod_name = f"dshgs_stage_{folder.name}_{hashlib.sha1(str(folder.resolve()).encode()).hexdigest()[:8]}"
    spec = importlib.util.spec_from_file_location(mod_name, file)
    if spec is None or spec.loader is None:
        raise DshgsError(f"{file}: cannot load stage module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = module
    try:
        spec.loader.exec_module(module)
    except DshgsError:
        raise
    except Exception as e:  # a broken stage file is a developer error: name it
        raise DshgsError(f"{file}: failed to import ({type(e).__name__}: {e})") from e
    missing = [a for a in ("VERSION", "INPUTS", "OUTPUTS", "PARAMS", "run") if not hasattr(module, a)]
    if missing:
        raise DshgsError(f"{file}: missing {', '.join(missing)} (see lib/dshgs/stage.py for the stage contract)")
    files = code_files(folder)
    return StageModule(
        name=folder.name, folder=folder, version=int(module.VERSION), inputs=list(module.INPUTS),
        outputs=list(module.OUTPUTS), params=dict(module.PARAMS), run=module.run,
        code_hash=code_digest(files), module=module, code_files=files,
        checkpoint_every=int(getattr(module, "CHECKPOINT_EVERY", 0)),
        check_params=getattr(module, "check_params", None),
        key_params=getattr(module, "key_params", None),
    )
