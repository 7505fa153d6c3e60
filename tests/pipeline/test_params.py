"""Typed stage configs (lib/dshgs/params.py): PARAMS, the range checks and the README
tables all come from one declaration."""
from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from dshgs.errors import DshgsError
from dshgs.params import check, defaults, from_params, markdown_table, param

REPO = Path(__file__).resolve().parents[2]


@dataclass
class Conf:
    mode: str = param("a", "the mode", choices=("a", "b"))
    rate: float = param(0.5, "a rate", lo=0, hi=1, lo_open=True)
    delta: object = param("auto", "a step", lo=1, auto=True, integer=True)
    names: list = param(["x"], "some names")


def test_defaults_and_typed_view():
    assert defaults(Conf) == {"mode": "a", "rate": 0.5, "delta": "auto", "names": ["x"]}
    a, b = defaults(Conf), defaults(Conf)
    a["names"].append("y")
    assert b["names"] == ["x"]                 # a list default is never shared
    c = from_params(Conf, {**defaults(Conf), "rate": 1.0})
    assert c.rate == 1.0 and c.mode == "a"
    with pytest.raises(DshgsError, match="unknown param.*ratee"):
        from_params(Conf, {"ratee": 1})


@pytest.mark.parametrize("bad, says", [({"mode": "c"}, "use one of a, b"), ({"rate": 0.0}, r"\(0, 1\]"),
                                       ({"rate": 1.5}, r"\(0, 1\]"), ({"delta": 0}, ">= 1"),
                                       ({"delta": 1.5}, "an integer"), ({"delta": "fast"}, "an integer"),
                                       ({"rate": True}, "a number")])
def test_checks_name_the_param_the_range_and_the_fix(bad, says):
    with pytest.raises(DshgsError, match=says) as e:
        check(Conf, bad, "02_roma")
    key = next(iter(bad))
    assert f"02_roma param {key}=" in str(e.value) and f"--set roma.{key}=" in str(e.value)


def test_good_values_pass():
    for good in ({"mode": "b"}, {"rate": 1}, {"rate": 1e-9}, {"delta": "auto"}, {"delta": 7}):
        check(Conf, good, "02_roma")


def test_markdown_table_lists_every_field_with_its_range():
    t = markdown_table(Conf).splitlines()
    assert t[0] == "| param | default | meaning |" and len(t) == 2 + 4
    assert t[3] == "| `rate` | `0.5` | a rate ((0, 1]) |"
    assert t[4] == "| `delta` | `'auto'` | a step (>= 1 or `auto`) |"


def test_stage_readme_param_tables_are_generated_from_the_configs():
    r = subprocess.run([sys.executable, str(REPO / "tools" / "param_tables.py"), "--check"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


@dataclass
class Ruled:
    lo: float = param(1.0, "the lower", lo=0)
    hi: float = param(2.0, "the upper", lo=0)

    @staticmethod
    def check_rules(p: dict) -> None:
        if p["lo"] > p["hi"]:
            raise DshgsError(f"lo={p['lo']} exceeds hi={p['hi']}")


def test_check_runs_the_rules_across_params_over_the_defaults():
    check(Ruled, {"lo": 1.5}, "00_x")                   # 1.5 <= the default hi 2.0
    with pytest.raises(DshgsError, match="lo=3.0 exceeds hi=2.0"):
        check(Ruled, {"lo": 3.0}, "00_x")               # the rule sees the default hi
    from dshgs.params import configure

    assert configure(Ruled, hi=5.0) == Ruled(1.0, 5.0)
    with pytest.raises(DshgsError, match="unknown param"):
        configure(Ruled, high=5.0)
    with pytest.raises(DshgsError, match="exceeds"):
        configure(Ruled, lo=9.0)


def test_every_stage_declares_its_typed_config_and_pipeline_yaml_repeats_no_default():
    """One source of defaults: each stage's PARAMS are its CONFIG's defaults, and
    pipeline.yaml (stages' params and every profile) holds only values that differ."""
    import yaml

    from dshgs.pipeline.loader import load_stage

    raw = yaml.safe_load((REPO / "pipeline.yaml").read_text())
    repeated = []
    for folder in sorted((REPO / "stages").glob("[0-9][0-9]_*")):
        mod = load_stage(folder).module
        assert mod.PARAMS == defaults(mod.CONFIG), folder.name
        layers = [("stages", (raw["stages"][folder.name] or {}).get("params") or {})]
        layers += [(f"profiles.{p}", (v or {}).get(folder.name) or {}) for p, v in raw["profiles"].items()]
        for where, kv in layers:
            repeated += [f"{where}.{folder.name}.{k}" for k, v in kv.items() if mod.PARAMS.get(k) == v]
    assert repeated == []
