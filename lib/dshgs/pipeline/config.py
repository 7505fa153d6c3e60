"""`pipeline.yaml`: the DAG, default params, profiles and named datasets.

Resolution order of a stage's params, later wins:
  stage.py PARAMS defaults < pipeline.yaml `stages.<name>.params` < `profiles.<p>.<name>`
  < `datasets.<d>.params.<name>` < `--set name.key=value`.
Every key is checked: an unknown stage, key or param, or a value of the wrong type, is a
`DshgsError` naming it and the file.
"""
from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ..errors import DshgsError
from .loader import StageModule, load_stage

SOURCE = "source"
SOURCE_PARAMS = {"start": 0, "end": None, "stride": 1, "max_side": None, "camera": 0, "focal": None}
SOURCE_TYPES = {"end": 100, "max_side": 480, "focal": 0.6}  # the type (and an example) of the params whose default is None
TOP_KEYS = {"version", "stages", "source", "profiles", "datasets", "default_profile"}
STAGE_KEYS = {"needs", "params", "resources"}
RESOURCE_KEYS = {"cpus", "mem_gb", "gpus", "timeout_min", "partition", "account"}
DATASET_KEYS = {"path", "params", "description"}


@dataclass
class StageSpec:
    name: str  # e.g. "05_static"
    needs: list[str]
    params: dict[str, Any]  # pipeline.yaml's params for it (validated against module.PARAMS)
    resources: dict[str, Any]
    module: StageModule

    @property
    def short(self) -> str:
        return self.name.split("_", 1)[1] if "_" in self.name else self.name


@dataclass
class Pipeline:
    path: Path
    stages: dict[str, StageSpec]  # in topological (file) order
    source_params: dict[str, Any]
    profiles: dict[str, dict[str, dict[str, Any]]]
    datasets: dict[str, dict[str, Any]]
    default_profile: str = "cpu"
    raw: dict = field(default_factory=dict, repr=False)

    # -- names ---------------------------------------------------------------------------
    def stage_name(self, name: str) -> str:
        """`05_static` or `static` -> `05_static`; `source` stays."""
        if name == SOURCE or name in self.stages:
            return name
        for full, spec in self.stages.items():
            if spec.short == name:
                return full
        raise DshgsError(f"unknown stage {name!r}; known: {', '.join(self.stages)} (or 'source')")

    def upstream(self, name: str) -> list[str]:
        """All stages `name` depends on (transitively), in pipeline order, excluding source."""
        seen: set[str] = set()

        def visit(n: str) -> None:
            for dep in self.stages[n].needs:
                if dep != SOURCE and dep not in seen:
                    seen.add(dep)
                    visit(dep)

        visit(name)
        return [n for n in self.stages if n in seen]

    # -- params --------------------------------------------------------------------------
    def resolve(self, profile: str | None = None, dataset: str | None = None,
                sets: list[str] | None = None) -> dict[str, dict[str, Any]]:
        """Resolved params of every stage (and `source`), validated."""
        profile = profile or self.default_profile
        if profile not in self.profiles:
            raise DshgsError(f"unknown profile {profile!r} in {self.path}; known: {', '.join(self.profiles)}")
        out: dict[str, dict[str, Any]] = {SOURCE: dict(SOURCE_PARAMS)}
        out[SOURCE].update(self.source_params)
        for name, spec in self.stages.items():
            out[name] = copy.deepcopy(spec.module.params)
            out[name].update(copy.deepcopy(spec.params))
        layers = [(f"{self.path}: profiles.{profile}", self.profiles[profile])]
        if dataset and dataset in self.datasets:
            layers.append((f"{self.path}: datasets.{dataset}.params",
                           _require_mapping(self.datasets[dataset].get("params"), f"datasets.{dataset}.params",
                                            self.path)))
        for where, layer in layers:
            for stage, kv in layer.items():
                full = self._checked_stage(stage, where)
                for k, v in _require_mapping(kv, f"{where}.{stage}", self.path).items():
                    out[full][k] = self._checked_value(full, k, v, f"{where}.{stage}", out)
        for item in sets or []:
            stage, key, value = parse_set(item)
            full = self._checked_stage(stage, "--set")
            out[full][key] = self._checked_value(full, key, value, f"--set {item}", out)
        try:
            for name, spec in self.stages.items():  # ranges and combinations, the stage's own rules
                if spec.module.check_params is not None:
                    spec.module.check_params(out[name])
            from ..sources import SourceOptions  # the source options' ranges, checked as early

            SourceOptions.from_dict({k: v for k, v in out[SOURCE].items() if v is not None})
        except DshgsError as e:  # name where the values came from
            raise DshgsError(f"{self.path}{' or --set' if sets else ''}: {e}") from None
        return out

    def _checked_stage(self, stage: str, where: str) -> str:
        try:
            return self.stage_name(str(stage))
        except DshgsError:
            raise DshgsError(f"{where}: unknown stage {stage!r} in {self.path}; known: "
                             f"{', '.join(self.stages)}, source") from None

    def _checked_value(self, stage: str, key: str, value: Any, where: str, current: dict) -> Any:
        schema = SOURCE_PARAMS if stage == SOURCE else self.stages[stage].module.params
        if key not in schema:
            raise DshgsError(f"{where}: {stage} has no param {key!r}; use one of its params: {', '.join(sorted(schema))}")
        default = SOURCE_TYPES.get(key, schema[key]) if stage == SOURCE else schema[key]
        return coerce(value, default, f"{where}: {stage}.{key}")


def coerce(value: Any, default: Any, where: str) -> Any:
    """Check `value` against the type of `default` (the schema). Ints pass as floats; a param
    whose default is "auto" also takes a number (the stage's check_params checks its range)."""
    if default is None:
        return value
    if value is None:
        raise DshgsError(f"{where} must be {type(default).__name__} (like {default!r}), got null; "
                         "give a value or leave the key out for the default")
    if default == "auto" and isinstance(value, (int, float)) and not isinstance(value, bool):
        return value
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
    elif isinstance(default, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif isinstance(default, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            try:
                return float(value)
            except OverflowError:
                raise DshgsError(f"{where}={str(value)[:20]}... is too large for a float; give a smaller "
                                 "number") from None
    elif isinstance(value, type(default)):
        return value
    raise DshgsError(f"{where} must be {type(default).__name__} (like {default!r}), got {value!r}")


def parse_set(item: str) -> tuple[str, str, Any]:
    """`STAGE.KEY=VALUE` -> (stage, key, value parsed as YAML, so 3 -> int, true -> bool)."""
    m = re.fullmatch(r"([A-Za-z0-9_]+)\.([A-Za-z0-9_]+)=(.*)", item.strip())
    if not m:
        raise DshgsError(f"--set {item!r}: expected STAGE.KEY=VALUE, e.g. --set static.iterations=500")
    try:
        value = yaml.safe_load(m.group(3)) if m.group(3) != "" else ""
    except yaml.YAMLError:
        value = m.group(3)
    return m.group(1), m.group(2), value


def _require_mapping(value: Any, where: str, path: Path) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise DshgsError(f"{path}: {where} must be a mapping, got {type(value).__name__}")
    return value


def _unknown(keys, allowed, where: str, path: Path) -> None:
    extra = sorted(set(keys) - set(allowed))
    if extra:
        raise DshgsError(f"{path}: unknown key(s) {', '.join(map(repr, extra))} in {where}; "
                         f"allowed: {', '.join(sorted(allowed))}")


def load_pipeline(path: str | Path) -> Pipeline:
    """Parse and validate `pipeline.yaml`; stage folders live in `stages/` beside it."""
    path = Path(path)
    if not path.is_file():
        raise DshgsError(f"{path}: pipeline config not found; pass --config PATH to a pipeline.yaml")
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except UnicodeDecodeError as e:
        raise DshgsError(f"{path}: not UTF-8 text (byte {e.start}); save it as UTF-8") from None
    except OSError as e:
        raise DshgsError(f"{path}: cannot be read ({e.strerror}); check the file") from None
    except (yaml.YAMLError, RecursionError) as e:
        line = getattr(getattr(e, "problem_mark", None), "line", None)
        raise DshgsError(f"{path}: not valid YAML" + (f" (line {line + 1})" if line is not None else "")
                         + "; fix the syntax there (indentation, quotes, brackets)") from None
    raw = _require_mapping(raw, "the top level", path)
    _unknown(raw, TOP_KEYS, "the top level", path)
    stages_dir = path.parent / "stages"
    stages: dict[str, StageSpec] = {}
    for name, spec in _require_mapping(raw.get("stages"), "stages", path).items():
        spec = _require_mapping(spec, f"stages.{name}", path)
        _unknown(spec, STAGE_KEYS, f"stages.{name}", path)
        if not re.fullmatch(r"\d\d_[a-z0-9_]+", str(name)):
            raise DshgsError(f"{path}: stage name {name!r} must look like NN_name, e.g. 05_static")
        folder = stages_dir / name
        if not (folder / "stage.py").is_file():
            raise DshgsError(f"{path}: stage {name!r} has no {folder / 'stage.py'}; create it or remove the stage")
        module = load_stage(folder)
        needs = spec.get("needs") or []
        if not isinstance(needs, list) or not all(isinstance(d, str) for d in needs):
            raise DshgsError(f"{path}: stages.{name}.needs must be a list of stage names, got {needs!r:.60}")
        for dep in needs:
            if dep != SOURCE and dep not in stages:
                raise DshgsError(f"{path}: stages.{name}.needs names {dep!r}, which is not a stage declared "
                                 f"before it (declare stages in dependency order)")
        if sorted(needs) != sorted(module.inputs):
            raise DshgsError(f"{path}: stages.{name}.needs {needs} differs from INPUTS {module.inputs} in "
                             f"{folder / 'stage.py'}; make them agree")
        resources = _require_mapping(spec.get("resources"), f"stages.{name}.resources", path)
        _unknown(resources, RESOURCE_KEYS, f"stages.{name}.resources", path)
        params = _require_mapping(spec.get("params"), f"stages.{name}.params", path)
        for k, v in params.items():
            if k not in module.params:
                raise DshgsError(f"{path}: stages.{name}.params has unknown param {k!r}; "
                                 f"known params of {name}: {', '.join(sorted(module.params))}")
            params[k] = coerce(v, module.params[k], f"{path}: stages.{name}.params.{k}")
        stages[name] = StageSpec(name, needs, params, resources, module)
    if not stages:
        raise DshgsError(f"{path}: declares no stages; restore the `stages:` section (see the repository's "
                         "pipeline.yaml)")
    source_params = _require_mapping(raw.get("source"), "source", path)
    for k, v in source_params.items():
        if k not in SOURCE_PARAMS:
            raise DshgsError(f"{path}: source has unknown param {k!r}; allowed: {', '.join(SOURCE_PARAMS)}")
        source_params[k] = coerce(v, SOURCE_TYPES.get(k, SOURCE_PARAMS[k]), f"{path}: source.{k}")
    profiles = _require_mapping(raw.get("profiles"), "profiles", path) or {"cpu": {}}
    for p, layer in profiles.items():
        profiles[p] = _require_mapping(layer, f"profiles.{p}", path)
    datasets = _require_mapping(raw.get("datasets"), "datasets", path)
    for d, spec in datasets.items():
        spec = _require_mapping(spec, f"datasets.{d}", path)
        _unknown(spec, DATASET_KEYS, f"datasets.{d}", path)
        if "path" not in spec:
            raise DshgsError(f"{path}: datasets.{d} needs a `path`")
        datasets[d] = spec
    pipe = Pipeline(path, stages, source_params, profiles, datasets,
                    default_profile=str(raw.get("default_profile", "cpu")), raw=raw)
    for p in profiles:  # validate every profile's and dataset's params now, not at first use
        pipe.resolve(profile=p)
    for d in datasets:
        pipe.resolve(dataset=d)
    return pipe
