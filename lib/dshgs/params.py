"""One typed config per stage: defaults, types, one-line docs and ranges in one place.

    @dataclass
    class MatchConfig:
        delta_max: int = param(5, "largest Δt delta auto may pick", lo=1)
        mode: str = param("dense", "classical matcher", choices=("dense", "sparse"))

    PARAMS = defaults(MatchConfig)                  # stage.py: the runner's type schema
    def check_params(p): check(MatchConfig, p, "02_roma")   # ranges, then MatchConfig.check_rules
    conf = from_params(MatchConfig, ctx.params)     # the library's typed view
    conf = configure(MatchConfig, delta_max=3)      # tests and tools: defaults overlaid, checked
    markdown_table(MatchConfig)                     # the README's param table

Imports nothing heavy: stage modules load this for every CLI command.
"""
from __future__ import annotations

import dataclasses
from typing import Any

from .errors import DshgsError


def param(default: Any, doc: str, *, choices: tuple | None = None, lo: float | None = None,
          hi: float | None = None, lo_open: bool = False, hi_open: bool = False, auto: bool = False,
          integer: bool = False):
    """A config field. choices: allowed values; lo/hi: an inclusive range (open with
    lo_open/hi_open); auto: the string "auto" is allowed besides the range; integer: the
    number must be whole (for a field whose default is "auto", which the types cannot say)."""
    meta = {"doc": doc, "choices": choices, "lo": lo, "hi": hi, "lo_open": lo_open, "hi_open": hi_open,
            "auto": auto, "integer": integer}
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _default(f: dataclasses.Field) -> Any:
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def defaults(cls) -> dict[str, Any]:
    """{name: default} of every field: a stage's PARAMS."""
    return {f.name: _default(f) for f in dataclasses.fields(cls)}


def _range_text(m: dict) -> str:
    lo, hi = m["lo"], m["hi"]
    if lo is not None and hi is not None:
        return f"{'(' if m['lo_open'] else '['}{lo}, {hi}{')' if m['hi_open'] else ']'}"
    if lo is not None:
        return f"{'>' if m['lo_open'] else '>='} {lo}"
    return f"{'<' if m['hi_open'] else '<='} {hi}"


def check(cls, params: dict, stage: str) -> None:
    """Choices and ranges of the keys present in `params`, then the config's rules across
    params (its `check_rules(p)`, on `params` over the defaults); DshgsError naming the
    param and the fix. Types are the runner's job (config.py checks them against the defaults)."""
    _check_fields(cls, params, stage)
    rules = getattr(cls, "check_rules", None)
    if rules is not None:
        rules({**defaults(cls), **params})


def _check_fields(cls, params: dict, stage: str) -> None:
    short = stage.split("_", 1)[-1] if stage[:2].isdigit() else None
    for f in dataclasses.fields(cls):
        if f.name not in params:
            continue
        v, m = params[f.name], f.metadata
        fix = f"(--set {short}.{f.name}=...)" if short else f"(the {cls.__name__} field {f.name})"
        if m.get("choices") and v not in m["choices"]:
            raise DshgsError(f"{stage} param {f.name}={v!r}: use one of "
                             f"{', '.join(map(str, m['choices']))} {fix}")
        if m.get("lo") is None and m.get("hi") is None:
            continue
        if m.get("auto") and v == "auto":
            continue
        if isinstance(v, bool) or not isinstance(v, int if m.get("integer") else (int, float)):
            raise DshgsError(f"{stage} param {f.name}={v!r}: use {'an integer' if m.get('integer') else 'a number'} "
                             f"{_range_text(m)}"
                             f"{' or auto' if m.get('auto') else ''} {fix}")
        lo, hi = m["lo"], m["hi"]
        bad = ((lo is not None and (v <= lo if m["lo_open"] else v < lo))
               or (hi is not None and (v >= hi if m["hi_open"] else v > hi)))
        if bad:
            raise DshgsError(f"{stage} param {f.name}={v!r} is out of range: use a value {_range_text(m)} {fix}")


def from_params(cls, params: dict):
    """The typed config from resolved params (unknown keys are an error: a typo never
    silently falls back to a default)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(params) - names)
    if unknown:
        raise DshgsError(f"{cls.__name__}: unknown param(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
    return cls(**params)


def markdown_table(cls) -> str:
    """| param | default | meaning | rows of every field (the stage README's table)."""
    rows = ["| param | default | meaning |", "|---|---|---|"]
    for f in dataclasses.fields(cls):
        m = f.metadata
        extra = []
        if m.get("choices"):
            extra.append("one of " + ", ".join(f"`{c}`" for c in m["choices"]))
        elif m.get("lo") is not None or m.get("hi") is not None:
            extra.append(_range_text(m) + (" or `auto`" if m.get("auto") else ""))
        doc = m.get("doc", "") + (f" ({'; '.join(extra)})" if extra else "")
        rows.append(f"| `{f.name}` | `{_default(f)!r}` | {doc} |")
    return "\n".join(rows) + "\n"


def configure(cls, **overrides):
    """`cls` with `overrides` over its defaults, checked like a stage's params (ranges and
    rules): how tests, benchmarks and tools build a config."""
    from_params(cls, overrides)  # unknown names first: a typo is an error, not a default
    check(cls, overrides, cls.__name__)
    return cls(**overrides)
