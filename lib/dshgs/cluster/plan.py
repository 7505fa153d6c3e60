"""The cluster plan: one job per stage that is not cached, chained by `afterok`.

Pure data (no SLURM needed), so the plan is unit-tested on its own: which stages become
jobs, what each depends on, and what resources it asks for.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..pipeline.config import SOURCE
from ..pipeline.runner import Plan

# what a job asks for when pipeline.yaml's `resources` says nothing
DEFAULT_RESOURCES = {"cpus": 2, "mem_gb": 8, "gpus": 0, "timeout_min": 60, "partition": None, "account": None}
SOURCE_RESOURCES = {"cpus": 1, "mem_gb": 4, "gpus": 0, "timeout_min": 30}


@dataclass
class JobSpec:
    dataset: str
    stage: str  # "source" or "NN_stage"
    key: str
    needs: list[str]  # stages of the same dataset whose jobs must succeed first
    resources: dict[str, Any]
    command: list[str] = field(default_factory=list)  # the equivalent `dshgs run ... --only` command


def job_specs(p: Plan, overrides: dict[str, Any] | None = None, base_args: list[str] | None = None) -> list[JobSpec]:
    """Jobs for the steps of `p` that are not cached, in dependency order. A job depends on
    the jobs of its not-cached inputs only (cached inputs need no waiting)."""
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    pending = {s.name for s in p.steps if s.run}
    specs = []
    for s in p.steps:
        if not s.run:
            continue
        if s.name == SOURCE:
            res, needs = dict(DEFAULT_RESOURCES, **SOURCE_RESOURCES), []
        else:
            spec = p.pipeline.stages[s.name]
            res = dict(DEFAULT_RESOURCES, **spec.resources)
            needs = [d for d in spec.needs if d in pending]
        if overrides.get("gpus") is not None and res.get("gpus"):
            res["gpus"] = overrides["gpus"]  # --gpus-per-job applies to the stages that use a GPU
        res.update({k: v for k, v in overrides.items() if k != "gpus"})
        cmd = ["dshgs", "run", str(p.source_path), "--name", p.dataset, "--only", s.name, *(base_args or [])]
        specs.append(JobSpec(p.dataset, s.name, s.key, needs, res, cmd))
    return specs
