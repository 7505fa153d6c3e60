"""Plan and run the DAG over the artifact store.

`plan()` computes every step's cache key and says per step whether it is cached and, if
not, why (no artifact yet, params/code/upstream changed, damaged, forced). `execute()` runs
the steps that need it, each under a per-key lock, in a work folder renamed into place.
"""
from __future__ import annotations

import errno
import logging
import os
import re
import socket
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from ..errors import DshgsError
from ..stage import Context
from .codehash import changed_files
from .config import SOURCE, Pipeline
from .store import Checkpoint, Store, check_dataset_name, make_key

log = logging.getLogger("dshgs")
SOURCE_STAGE = "00_source"  # the folder of the ingested source in the store
SOURCE_VERSION = 1  # bump when ingestion changes what it writes
VERSIONED_PACKAGES = ("torch", "pycolmap", "opencv-contrib-python-headless", "onnxruntime", "numpy", "dshgs")


@dataclass
class Step:
    name: str  # "source" or "NN_stage"
    key: str
    params: dict
    input_keys: dict[str, str]
    cached: bool
    reason: str  # why it will (or would) run, or "cached"
    run: bool = False  # selected to run in this invocation
    seconds: float | None = None

    @property
    def folder_name(self) -> str:
        return SOURCE_STAGE if self.name == SOURCE else self.name


@dataclass
class Plan:
    dataset: str
    source_path: Path
    steps: list[Step]
    pipeline: Pipeline
    profile: str
    sets: list[str] = field(default_factory=list)

    def step(self, name: str) -> Step:
        return next(s for s in self.steps if s.name == name)


def expand_path(value: str, base: Path) -> Path:
    """`${VAR:-default}` and `$VAR` expansion; relative paths are relative to `base`."""
    def sub(m: re.Match) -> str:
        return os.environ.get(m.group(1)) or (m.group(2) or "")

    value = re.sub(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}", sub, value)
    p = Path(os.path.expandvars(value)).expanduser()
    return p if p.is_absolute() else (base / p)


def resolve_source(pipeline: Pipeline, source: str, name: str | None,
                   store_root: Path | None = None) -> tuple[str | None, Path, str]:
    """SOURCE (a dataset name or a path) -> (dataset entry name or None, path, store name)."""
    if source in pipeline.datasets:
        path = expand_path(str(pipeline.datasets[source]["path"]), pipeline.path.parent)
        return source, path, check_dataset_name(name or source)
    path = Path(source).expanduser()
    if not path.exists():
        known = ", ".join(pipeline.datasets) or "none"
        what = "a dangling symlink" if path.is_symlink() else "no such file or folder"
        raise DshgsError(f"{source}: {what}, and not a dataset in {pipeline.path}; check the path or use "
                         f"one of the datasets ({known})")
    from ..sources.naming import default_dataset_name

    return None, path, check_dataset_name(name or default_dataset_name(path, store_root))


def source_key(src, params: dict, store: Store) -> str:
    files = src.files_for_hash()
    digests = [store.digests.digest(f) for f in files]
    return make_key("source", f"v{SOURCE_VERSION}:{src.kind}", SOURCE_VERSION, params,
                    {"files": digests, "names": [Path(f).name for f in files]})


def _open_source(path: Path, params: dict):
    from ..sources import SourceOptions, open_source

    opts = SourceOptions(**{k: v for k, v in params.items() if v is not None})
    return open_source(path, opts)


def plan(pipeline: Pipeline, source: str, store: Store, *, name: str | None = None,
         profile: str | None = None, sets: list[str] | None = None, until: str | None = None,
         only: str | None = None, force: list[str] | None = None) -> tuple[Plan, Any]:
    """Keys, cache state and reasons for every step; marks the steps selected to run."""
    entry, path, dataset = resolve_source(pipeline, source, name, store.root)
    if entry is None:  # a derived name must not mix two sources in one store folder
        from ..sources.naming import check_same_source

        check_same_source(dataset, path, store.read_latest(dataset), named=name is not None)
    profile = profile or pipeline.default_profile
    params = pipeline.resolve(profile=profile, dataset=entry, sets=sets)
    src = _open_source(path, params[SOURCE])  # validates the input before anything is written
    steps: list[Step] = []
    keys: dict[str, str] = {}
    key = source_key(src, params[SOURCE], store)
    keys[SOURCE] = key
    steps.append(_step(store, dataset, SOURCE, key, params[SOURCE], {}, code=None, version=SOURCE_VERSION))
    for sname, spec in pipeline.stages.items():
        ins = {dep: keys[dep] for dep in spec.needs}
        # what the params leave open (01's backend auto: which models are installed) keys the
        # step too, so installing a model re-runs it instead of reusing the fallback's result
        keyed = params[sname]
        if spec.module.key_params is not None:
            keyed = {**keyed, "resolved": spec.module.key_params(dict(params[sname]))}
        k = make_key(sname, spec.module.code_hash, spec.module.version, keyed, ins)
        keys[sname] = k
        steps.append(_step(store, dataset, sname, k, params[sname], ins,
                           code=spec.module.code_hash, version=spec.module.version,
                           code_files=spec.module.code_files))
    # selection
    names = [s.name for s in steps]
    if only:
        target = pipeline.stage_name(only)
        selected = {target}
        step = next(s for s in steps if s.name == target)
        missing = [d for d in step.input_keys
                   if not next(s for s in steps if s.name == d).cached]
        if missing:
            raise DshgsError(f"--only {target}: its inputs {', '.join(missing)} are not cached; "
                             f"run without --only (or with --until {target}) first")
    elif until:
        target = pipeline.stage_name(until)
        selected = {SOURCE, target, *pipeline.upstream(target)} if target != SOURCE else {SOURCE}
    else:
        selected = set(names)
    forced = set()
    for f in force or []:
        forced |= set(names) if f in ("", "all") else {pipeline.stage_name(f)}
    for s in steps:
        if s.name not in selected:
            continue
        if s.name in forced:
            s.cached, s.reason = False, "forced (--force)"
        s.run = not s.cached
    return Plan(dataset, path, steps, pipeline, profile, list(sets or [])), src


def _step(store: Store, dataset: str, name: str, key: str, params: dict, ins: dict,
          code: str | None, version: int, code_files: dict | None = None) -> Step:
    folder = SOURCE_STAGE if name == SOURCE else name
    if (store.artifact(dataset, folder, key)).is_dir():
        problems = store.verify(dataset, folder, key)
        if not problems:
            return Step(name, key, params, ins, True, "cached")
        return Step(name, key, params, ins, False, "damaged: " + "; ".join(problems[:3]))
    return Step(name, key, params, ins, False,
                _why_not(store, dataset, folder, params, ins, code, version, code_files))


def _why_not(store: Store, dataset: str, folder: str, params: dict, ins: dict,
             code: str | None, version: int, code_files: dict | None = None) -> str:
    last = store.latest_artifact(dataset, folder)
    if last is None:
        return "no artifact yet"
    why = []
    if last.get("version") != version:
        why.append(f"version {last.get('version')} -> {version}")
    elif code is not None and last.get("code_hash") != code:
        changed = changed_files(last.get("code_files"), code_files or {}) if last.get("code_files") else []
        why.append("code changed: " + ", ".join(changed[:3]) + (f" (+{len(changed) - 3} more)" if len(changed) > 3 else "")
                   if changed else "stage code changed")
    diff = sorted(k for k in set(params) | set(last.get("params", {}))
                  if params.get(k) != last.get("params", {}).get(k))
    if diff:
        why.append("params changed: " + ", ".join(
            f"{k}={last.get('params', {}).get(k)!r}->{params.get(k)!r}" for k in diff[:4]))
    up = sorted(k for k in ins if last.get("input_keys", {}).get(k) != ins[k])
    if up:
        why.append("upstream changed: " + ", ".join(up))
    if not why:
        return "input files changed" if folder == SOURCE_STAGE else "not cached (key differs)"
    return "; ".join(why)


class _StageLog(logging.FileHandler):
    """A stage's log.txt. A write error (a full disk) is remembered in `failed` instead of
    printed as logging's traceback, so the user still gets the one-line error."""

    failed: BaseException | None = None

    def handleError(self, record) -> None:
        self.failed = sys.exc_info()[1]

    def close(self) -> None:
        try:
            super().close()
        except OSError as e:  # the final flush of a full disk
            self.failed = e
            stream, self.stream = self.stream, None
            if stream is not None:
                try:
                    stream.close()
                except OSError:
                    pass


class _PeakRSS:
    """Samples this process's resident memory while a stage runs (MiB)."""

    def __init__(self, interval: float = 0.05):
        self.interval, self.peak, self._stop = interval, 0.0, threading.Event()
        self._t = threading.Thread(target=self._loop, daemon=True)

    @staticmethod
    def rss_mb() -> float:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
        except OSError:
            return 0.0

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self.rss_mb())
            self._stop.wait(self.interval)

    def __enter__(self):
        self.peak = self.rss_mb()
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, self.rss_mb())


def package_versions() -> dict[str, str | None]:
    out = {}
    for p in VERSIONED_PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = None
    return out


def resolve_device(device: str) -> str:
    if device in ("cpu", "cuda"):
        if device == "cuda":
            import torch

            if not torch.cuda.is_available():
                raise DshgsError("--device cuda: no CUDA device is visible; use --device cpu or auto")
        return device
    if device != "auto":
        raise DshgsError(f"--device {device!r}: use auto, cpu or cuda")
    try:
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    except ImportError:
        return "cpu"


def execute(p: Plan, src, store: Store, *, device: str = "cpu", progress: bool = True) -> Plan:
    """Run the selected steps in order. Each step: lock its key, re-check (another process may
    have finished it meanwhile), compute in the work folder, finalize."""
    store.ensure_writable(p.dataset)
    keys = {s.name: s.key for s in p.steps}
    record = store.read_latest(p.dataset) or {}
    record.update(source=str(Path(p.source_path).resolve()), config=str(p.pipeline.path.resolve()),
                  profile=p.profile, sets=p.sets, keys=keys, started=time.time(), finished=None)
    store.write_latest(p.dataset, record)  # now, so status/export by NAME work during and after a failed run
    for s in p.steps:
        if not s.run:
            continue
        folder = s.folder_name
        with store.lock(p.dataset, folder, s.key, wait_log=log.info):
            if not s.reason.startswith("forced") and store.artifact(p.dataset, folder, s.key).is_dir():
                problems = store.verify(p.dataset, folder, s.key)
                if not problems:
                    log.info(f"{s.name}: computed by another process meanwhile ({s.key})")
                    s.run, s.cached, s.reason = False, True, "cached"
                    continue
                log.warning(f"{s.name}: artifact {s.key} is damaged ({'; '.join(problems[:3])}); recomputing")
                store.quarantine(p.dataset, folder, s.key)
            _run_step(p, s, src, store, keys, device, progress)
        s.cached = True
    store.write_latest(p.dataset, dict(record, finished=time.time()))
    return p


def _run_step(p: Plan, s: Step, src, store: Store, keys: dict, device: str, progress: bool) -> None:
    folder = s.folder_name
    work, resumed = store.prepare_work(p.dataset, folder, s.key)
    slog = logging.getLogger(f"dshgs.{s.name}")
    if slog.getEffectiveLevel() > logging.INFO:  # log.txt is part of the artifact: complete whoever calls us
        slog.setLevel(logging.INFO)
    handler = _StageLog(work / "log.txt")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    slog.addHandler(handler)
    slog.info(f"running ({s.reason}) key={s.key}" + (" resuming from checkpoint" if resumed else ""))
    t0 = time.time()
    try:
        with _PeakRSS() as mem:
            if s.name == SOURCE:
                from ..sources import ingest

                result = ingest(src, work, progress=progress) or {}
                spec = None
            else:
                spec = p.pipeline.stages[s.name]
                inputs = {dep: store.artifact(p.dataset, SOURCE_STAGE if dep == SOURCE else dep, keys[dep])
                          for dep in spec.needs}
                ckpt = Checkpoint(work, every=int(s.params.get("checkpoint_every", spec.module.checkpoint_every) or 0),
                                  log=slog)
                ctx = Context(out=work, inputs=inputs, params=dict(s.params), dataset=p.dataset,
                              device=device, stage=s.name, log=slog, checkpoint=ckpt, show_progress=progress)
                result = spec.module.run(ctx) or {}
    except BaseException as e:
        slog.removeHandler(handler)
        handler.close()
        if isinstance(e, DshgsError):
            raise DshgsError(f"{s.name}: {e}") from e
        if isinstance(e, (KeyboardInterrupt, SystemExit)):
            raise
        if isinstance(e, OSError) and e.errno == errno.ENOSPC:
            raise DshgsError(f"{s.name}: no space left on device while writing {work}; free space or pass "
                             f"--artifacts DIR on a larger disk (nothing was marked complete)") from e
        detail = traceback.format_exc()  # whole: the deepest frames alone rarely say which stage line
        try:
            (work / "error.txt").write_text(detail)
            where = f"traceback in {work / 'error.txt'}"
        except OSError:  # e.g. the disk is full: the one-line error must still come out
            where = "error.txt could not be written"
        raise DshgsError(f"{s.name} failed: {type(e).__name__}: {e} ({where})") from e
    s.seconds = time.time() - t0
    slog.info(f"done in {s.seconds:.1f} s, peak {mem.peak:.0f} MiB")
    slog.removeHandler(handler)
    handler.close()
    if getattr(handler.failed, "errno", None) == errno.ENOSPC:  # log.txt is incomplete: not a complete artifact
        raise DshgsError(f"{s.name}: no space left on device while writing {work / 'log.txt'}; free space or "
                         f"pass --artifacts DIR on a larger disk (nothing was marked complete)")
    manifest = {
        "stage": s.name, "key": s.key, "dataset": p.dataset, "input_keys": s.input_keys,
        "params": s.params, "version": SOURCE_VERSION if spec is None else spec.module.version,
        "code_hash": None if spec is None else spec.module.code_hash,
        "code_files": None if spec is None else spec.module.code_files,
        "outputs": [] if spec is None else spec.module.outputs,
        "result": result, "wall_seconds": round(s.seconds, 3), "peak_rss_mb": round(mem.peak, 1),
        "resumed": resumed, "device": device, "host": socket.gethostname(), "pid": os.getpid(),
        "started": t0, "versions": package_versions(), "reason": s.reason,
    }
    store.finalize(p.dataset, folder, s.key, work, manifest)
    log.info(f"{s.name}: done in {s.seconds:.1f} s ({s.key})")
