"""`dshgs submit`: hand the DAG to SLURM (or local subprocesses) through submitit.

Each not-cached stage of each source becomes one job running `run_stage` (the runner with
`--only STAGE`), chained with `afterok` on the jobs of its inputs. The content-hashed store
on a shared filesystem makes this safe: a job whose artifact is already there does nothing,
and resubmitting skips what finished. Job records live in `<artifacts>/<dataset>/jobs.json`.

Job state is read without `sacct` (many small clusters run without accounting, and submitit
then waits forever on a job that died hard): the artifact in the store means done, submitit's
result file says success or error, `squeue` says pending or running, and a job that is in
none of these has died (its stderr tail is shown).
"""
from __future__ import annotations

import json
import logging
import pickle
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import submitit

from ..errors import DshgsError
from ..pipeline import Store, execute, load_pipeline, plan
from ..pipeline.store import write_json_atomic
from .plan import JobSpec, job_specs

log = logging.getLogger("dshgs.submit")


class StageJob(submitit.helpers.Checkpointable):
    """One stage of one source, as a submitit job. On preemption or timeout SLURM signals the
    job, submitit calls `checkpoint`, and the requeued job re-runs this call: the runner's
    work folder keeps the stage's last checkpoint, so it resumes from there."""

    def __call__(self, config: str, source: str, name: str, stage: str, artifacts: str,
                 profile: str | None, sets: list[str], device: str = "auto") -> dict:
        from ..pipeline.runner import resolve_device

        logging.basicConfig(level=logging.INFO, format="[dshgs] %(name)s: %(message)s")
        store = Store(artifacts)
        p, src = plan(load_pipeline(config), source, store, name=name, profile=profile, sets=sets, only=stage)
        execute(p, src, store, device=resolve_device(device), progress=False)
        s = p.step(stage)
        return {"stage": stage, "key": s.key, "seconds": s.seconds}


def _executor(kind: str, folder: Path, res: dict, job_name: str, dependency: str | None):
    """A submitit executor for one job (`--executor local` runs plain subprocesses instead)."""
    if kind == "slurm":
        if shutil.which("sbatch") is None:
            raise DshgsError("--executor slurm: `sbatch` is not on PATH; run on a SLURM login node or use --executor local")
        ex = submitit.SlurmExecutor(folder=folder)
        params: dict[str, Any] = dict(job_name=job_name, time=int(res["timeout_min"]), cpus_per_task=int(res["cpus"]),
                                      mem=f"{int(res['mem_gb'])}G", signal_delay_s=60, use_srun=False)
        if res.get("gpus"):
            params["gpus_per_node"] = int(res["gpus"])
        if res.get("partition"):
            params["partition"] = res["partition"]
        if res.get("account"):
            params["account"] = res["account"]
        if dependency:
            params["dependency"] = dependency
        ex.update_parameters(**params)
        return ex
    raise DshgsError(f"--executor {kind!r}: use slurm or local")


def jobs_file(store: Store, dataset: str) -> Path:
    return store.root / dataset / "jobs.json"


def read_jobs(store: Store, dataset: str) -> dict:
    try:
        return json.loads(jobs_file(store, dataset).read_text())
    except (OSError, ValueError):
        return {}


def submit(sources: list[str], *, executor: str, config: str, artifacts: str, profile: str | None = None,
           sets: list[str] | None = None, overrides: dict[str, Any] | None = None, device: str = "auto",
           wait: bool = False, timeout_s: float = 3600) -> dict[str, list[dict]]:
    """Submit every source's not-cached stages. Returns per dataset the job records."""
    pipe, store = load_pipeline(config), Store(artifacts)
    plans = []
    for source in sources:  # plan (and so validate) every source before submitting anything
        p, _ = plan(pipe, source, store, profile=profile, sets=sets)
        plans.append((source, p))
    out: dict[str, list[dict]] = {}
    base_args = ["--config", str(Path(config).resolve()), "--artifacts", str(Path(artifacts).resolve())]
    if profile:
        base_args += ["--profile", profile]
    for s in sets or []:
        base_args += ["--set", s]
    threads = []
    for source, p in plans:
        store.ensure_writable(p.dataset)
        specs = job_specs(p, overrides, base_args)
        folder = store.root / ".jobs" / p.dataset
        args = (str(Path(config).resolve()), str(p.source_path), p.dataset)
        if executor == "slurm":
            out[p.dataset] = _submit_slurm(specs, folder, args, store, profile, sets or [], device)
        else:  # local: each source in its own thread, its stages in order, each a subprocess
            recs: list[dict] = []
            out[p.dataset] = recs
            t = threading.Thread(target=_run_local, args=(specs, folder, args, store, profile, sets or [],
                                                          device, recs), daemon=True)
            t.start()
            threads.append(t)
        if not specs:
            log.info(f"{p.dataset}: everything is cached; nothing to submit")
    if executor == "local":
        for t in threads:
            t.join()
    elif wait:
        wait_for(store, list(out), timeout_s=timeout_s)
    return out


def _record(store: Store, spec: JobSpec, job_id: str, executor: str, folder: Path) -> dict:
    rec = {"stage": spec.stage, "key": spec.key, "job_id": str(job_id), "executor": executor,
           "folder": str(folder), "needs": spec.needs, "resources": spec.resources,
           "submitted": time.time(), "resubmit": " ".join(spec.command)}
    jobs = read_jobs(store, spec.dataset)
    jobs[spec.stage] = rec
    write_json_atomic(jobs_file(store, spec.dataset), jobs)
    return rec


def _submit_slurm(specs, folder, args, store, profile, sets, device) -> list[dict]:
    ids: dict[str, str] = {}
    recs = []
    for spec in specs:
        dep = ":".join(ids[d] for d in spec.needs if d in ids)
        ex = _executor("slurm", folder, spec.resources, f"dshgs-{spec.dataset}-{spec.stage}",
                       f"afterok:{dep}" if dep else None)
        job = ex.submit(StageJob(), *args, spec.stage, str(store.root.resolve()), profile, sets, device)
        ids[spec.stage] = job.job_id
        recs.append(_record(store, spec, job.job_id, "slurm", folder))
        log.info(f"{spec.dataset}/{spec.stage}: SLURM job {job.job_id}" + (f" after {dep}" if dep else ""))
    return recs


def _run_local(specs, folder, args, store, profile, sets, device, recs) -> None:
    """The same jobs as local subprocesses (`dshgs run ... --only STAGE`), in dependency order;
    a job whose input failed is not started."""
    failed: set[str] = set()
    folder.mkdir(parents=True, exist_ok=True)
    for spec in specs:
        job_id = f"local-{spec.stage}-{int(time.time() * 1000)}"
        rec = _record(store, spec, job_id, "local", folder)
        recs.append(rec)
        if any(d in failed for d in spec.needs):
            failed.add(spec.stage)
            (folder / f"{job_id}_0_result.pkl").write_bytes(pickle.dumps(("error", "an input's job failed")))
            continue
        cmd = [sys.executable, "-m", "dshgs.cli", "run", *spec.command[2:], "--device", device, "--no-progress"]
        with open(folder / f"{job_id}_0_log.err", "w") as err, open(folder / f"{job_id}_0_log.out", "w") as out:
            code = subprocess.run(cmd, stdout=out, stderr=err).returncode  # argv list: no shell
        outcome = ("success", None) if code == 0 else ("error", f"exit code {code}")
        (folder / f"{job_id}_0_result.pkl").write_bytes(pickle.dumps(outcome))
        if code != 0:
            failed.add(spec.stage)
            log.error(f"{spec.dataset}/{spec.stage}: local job failed (exit {code}); `dshgs status {spec.dataset}` shows why")


# -- state without sacct -----------------------------------------------------------------
def _squeue_state(job_id: str) -> str | None:
    """PENDING/RUNNING/... from squeue, BLOCKED for a job whose dependency failed."""
    if shutil.which("squeue") is None:
        return None
    try:
        r = subprocess.run(["squeue", "-h", "-j", job_id, "-o", "%T %r"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return None
    lines = r.stdout.strip().splitlines()
    if r.returncode != 0 or not lines:
        return None
    state, _, reason = lines[0].partition(" ")
    return "BLOCKED" if "DependencyNeverSatisfied" in reason else state


def _tail(path: Path, n: int = 12) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def job_state(store: Store, dataset: str, rec: dict) -> dict:
    """{"state": COMPLETED|FAILED|PENDING|RUNNING|DIED, "stderr": tail when it failed}."""
    from ..pipeline.runner import SOURCE_STAGE

    folder_name = SOURCE_STAGE if rec["stage"] == "source" else rec["stage"]
    if store.artifact(dataset, folder_name, rec["key"]).is_dir():
        return {"state": "COMPLETED"}
    folder, jid = Path(rec["folder"]), rec["job_id"]
    result = next(iter(folder.glob(f"{jid}_*_result.pkl")), None)
    stderr = next(iter(folder.glob(f"{jid}_*_log.err")), None)
    if result is not None:
        try:
            with open(result, "rb") as f:  # our own job's result file, written by submitit
                outcome = pickle.load(f)
        except Exception:
            outcome = ("error", "unreadable result file")
        if outcome[0] == "success":
            return {"state": "COMPLETED"}
        return {"state": "FAILED", "stderr": _tail(stderr) if stderr else str(outcome[1])[-2000:]}
    if store.is_locked(dataset, folder_name, rec["key"]):
        return {"state": "RUNNING"}
    sq = _squeue_state(jid) if rec["executor"] == "slurm" else None
    if sq == "BLOCKED":
        return {"state": "BLOCKED", "stderr": "an input's job failed; fix it and resubmit"}
    if sq:
        return {"state": sq}
    # not queued, no result: give SLURM a moment after submission, then call it dead
    if time.time() - rec["submitted"] < 10:
        return {"state": "PENDING"}
    return {"state": "DIED", "stderr": (_tail(stderr) if stderr else "") or "no log: the job died before starting"}


def wait_for(store: Store, datasets: list[str], timeout_s: float = 3600, poll_s: float = 1.0) -> dict:
    """Poll until every job of `datasets` completed or failed (or the timeout passes)."""
    deadline = time.time() + timeout_s
    while True:
        states = {d: {st: job_state(store, d, rec)["state"] for st, rec in read_jobs(store, d).items()}
                  for d in datasets}
        active = [s for d in states.values() for s in d.values() if s in ("PENDING", "RUNNING", "CONFIGURING", "COMPLETING")]
        if not active:
            return states
        if time.time() > deadline:
            raise DshgsError(f"jobs still active after {timeout_s:.0f} s: {states}; check `squeue`")
        time.sleep(poll_s)
