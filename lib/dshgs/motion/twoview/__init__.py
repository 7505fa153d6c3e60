"""The two-view motion test, stage 03 (paper §3.1, Eq. 1). Entry: run.run; the classifier:
`classify_sequence`.

Names are loaded on first use, so that `from dshgs.motion.twoview.config import ...` (what
the stage module needs at load time) does not import numpy/OpenCV."""
from __future__ import annotations

from importlib import import_module

_WHERE = {
    "ClassifyConfig": "config",
    "ClassifyResult": "classify", "classify_sequence": "classify", "decide": "classify",
    "PairModel": "pair_model", "fit_pair_model": "pair_model", "guess_K": "pair_model",
    "Observation": "density", "aggregate": "density", "observe": "density",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
