"""Stage 03: which instances move (paper §3.1, Eq. 1). Entry: `classify_sequence`."""
from .classify import DEFAULTS, ClassifyResult, classify_sequence, decide, resolve_params
from .degenerate import PairModel, fit_pair_model, guess_K
from .density import Observation, aggregate, observe

__all__ = ["DEFAULTS", "ClassifyResult", "classify_sequence", "decide", "resolve_params",
           "PairModel", "fit_pair_model", "guess_K", "Observation", "aggregate", "observe"]
