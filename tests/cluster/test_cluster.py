"""`dshgs submit`: the plan without SLURM, the local executor, and a real single-node SLURM."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dshgs.cluster.plan import job_specs
from dshgs.pipeline import Store, load_pipeline, plan

from slurm_cluster import LocalSlurm, available

TOY = Path(__file__).resolve().parents[1] / "fixtures" / "toy" / "pipeline.yaml"


def make_frames(folder: Path, n: int, seed: int) -> Path:
    import cv2

    folder.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:05d}.png"), rng.integers(0, 255, (16, 16, 3), dtype=np.uint8))
    return folder


def test_plan_jobs_dependencies_and_resources(tmp_path):
    frames = make_frames(tmp_path / "a", 3, 0)
    store = Store(tmp_path / "art")
    p, _ = plan(load_pipeline(TOY), str(frames), store, name="a")
    specs = job_specs(p, {"partition": "gpu", "gpus": 4})
    assert [s.stage for s in specs] == ["source", "01_count", "02_double", "03_slow"]
    assert [s.needs for s in specs] == [[], ["source"], ["01_count"], ["02_double"]]
    res = {s.stage: s.resources for s in specs}
    assert res["01_count"]["cpus"] == 1 and res["01_count"]["gpus"] == 0  # CPU stage keeps 0 GPUs
    assert res["03_slow"]["gpus"] == 4 and res["03_slow"]["partition"] == "gpu"
    assert specs[1].command[:2] == ["dshgs", "run"] and "--only" in specs[1].command
    # with the first two cached, only the rest are jobs and they wait on nothing cached
    from dshgs.pipeline import execute
    p2, src = plan(load_pipeline(TOY), str(frames), store, name="a", until="01_count")
    execute(p2, src, store, progress=False)
    p3, _ = plan(load_pipeline(TOY), str(frames), store, name="a")
    specs = job_specs(p3)
    assert [(s.stage, s.needs) for s in specs] == [("02_double", []), ("03_slow", ["02_double"])]


def _submit(args, cwd=None):
    return subprocess.run([sys.executable, "-m", "dshgs.cli", "submit", *args], capture_output=True, text=True,
                          timeout=600, cwd=cwd)


def _check_done(store: Store, name: str) -> None:
    latest_keys = {}
    for stage in ("00_source", "01_count", "02_double", "03_slow"):
        arts = [d for d in (store.root / name / stage).iterdir() if not d.name.startswith(".")]
        assert len(arts) == 1, (name, stage, arts)
        man = json.loads((arts[0] / "manifest.json").read_text())
        assert man["key"] == arts[0].name and store.verify(name, stage, arts[0].name) == []
        latest_keys[stage] = man
    res = json.loads((store.root / name / "03_slow" / latest_keys["03_slow"]["key"] / "result.json").read_text())
    assert res["sum"] == 2 * latest_keys["01_count"]["result"]["n"] * 21  # steps 1..6


def test_local_executor_runs_two_sources(tmp_path):
    a, b = make_frames(tmp_path / "a", 3, 0), make_frames(tmp_path / "b", 4, 1)
    art = tmp_path / "art"
    r = _submit([str(a), str(b), "--executor", "local", "--config", str(TOY), "--artifacts", str(art)])
    assert r.returncode == 0, r.stdout + r.stderr
    store = Store(art)
    _check_done(store, "a")
    _check_done(store, "b")
    r = _submit([str(a), "--executor", "local", "--config", str(TOY), "--artifacts", str(art)])
    assert "nothing submitted" in r.stdout  # resubmitting skips what finished


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    why = available()
    if why:
        pytest.skip(f"no local SLURM: {why}")
    cluster = LocalSlurm(tmp_path_factory.mktemp("slurm")).start()
    yield cluster
    cluster.stop()


def test_slurm_two_sources_then_a_failure(slurm, tmp_path):
    a, b = make_frames(tmp_path / "a", 3, 0), make_frames(tmp_path / "b", 4, 1)
    art = tmp_path / "art"
    base = ["--executor", "slurm", "--config", str(TOY), "--artifacts", str(art), "--wait"]
    r = _submit([str(a), str(b), *base])
    assert r.returncode == 0, r.stdout + r.stderr
    store = Store(art)
    _check_done(store, "a")
    _check_done(store, "b")
    jobs = json.loads((art / "a" / "jobs.json").read_text())
    assert set(jobs) == {"source", "01_count", "02_double", "03_slow"} and all(j["job_id"].isdigit() for j in jobs.values())
    # a job that raises: reported FAILED with its stderr, dependents BLOCKED, nothing complete
    r = _submit([str(a), *base, "--set", "double.fail=true"])
    assert r.returncode == 1
    assert "FAILED" in r.stdout and "BLOCKED" in r.stdout
    st = subprocess.run([sys.executable, "-m", "dshgs.cli", "status", str(a), "--name", "a", "--config", str(TOY),
                         "--artifacts", str(art), "--set", "double.fail=true"], capture_output=True, text=True)
    assert "toy failure requested" in st.stdout and "resubmit:" in st.stdout, st.stdout
    subprocess.run(["scancel", "-u", "root"], capture_output=True)
    # a job that dies hard (os._exit, no result file): DIED, and we do not hang without sacct
    r = _submit([str(a), *base, "--set", "double.crash=true"])
    assert r.returncode == 1 and "DIED" in r.stdout, r.stdout + r.stderr
    subprocess.run(["scancel", "-u", "root"], capture_output=True)
