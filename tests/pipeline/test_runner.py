"""The runner on a toy pipeline of real stages: caching, invalidation, crash/resume,
tamper detection, concurrency, selection flags and config validation."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dshgs.errors import DshgsError
from dshgs.pipeline import Store, execute, load_pipeline, plan

TOY = Path(__file__).resolve().parents[1] / "fixtures" / "toy" / "pipeline.yaml"


def run_toy(frames, store, **kw):
    p, src = plan(load_pipeline(TOY), str(frames), store, name="toy", **kw)
    execute(p, src, store, progress=False)
    return {s.name: s for s in p.steps}


def ran(log: Path) -> list[str]:
    return [line.split()[0] for line in log.read_text().splitlines()] if log.exists() else []


@pytest.fixture
def env(tmp_path, tiny_frames, monkeypatch):
    log = tmp_path / "toy.log"
    monkeypatch.setenv("TOY_LOG", str(log))
    return tiny_frames, Store(tmp_path / "artifacts"), log


def test_first_run_then_nothing(env):
    frames, store, log = env
    steps = run_toy(frames, store)
    assert ran(log) == ["01_count", "02_double", "03_slow"]
    res = json.loads((store.artifact("toy", "03_slow", steps["03_slow"].key) / "result.json").read_text())
    assert res == {"sum": 6 * (1 + 2 + 3 + 4 + 5 + 6), "resumed_from": 0}  # 3 frames * 2 = 6
    man = store.manifest("toy", "03_slow", steps["03_slow"].key)
    assert man["input_keys"] == {"02_double": steps["02_double"].key}
    assert set(man["files"]) == {"result.json", "log.txt"}
    assert man["versions"]["torch"] and man["peak_rss_mb"] > 0 and man["wall_seconds"] >= 0
    log.unlink()
    steps2 = run_toy(frames, store)
    assert ran(log) == [] and all(s.cached for s in steps2.values())


def test_param_change_reruns_exactly_dependents_and_flip_back_reuses(env):
    frames, store, log = env
    base = run_toy(frames, store)
    log.unlink()
    changed = run_toy(frames, store, sets=["slow.steps=3"])
    assert ran(log) == ["03_slow"]
    assert changed["02_double"].key == base["02_double"].key and changed["03_slow"].key != base["03_slow"].key
    log.unlink()
    run_toy(frames, store, sets=["01_count.scale=2"])
    assert ran(log) == ["01_count", "02_double", "03_slow"]
    log.unlink()
    back = run_toy(frames, store)
    assert ran(log) == [] and back["03_slow"].key == base["03_slow"].key


def test_dry_run_reasons(env):
    frames, store, log = env
    run_toy(frames, store)
    p, _ = plan(load_pipeline(TOY), str(frames), store, name="toy", sets=["03_slow.steps=2"])
    reasons = {s.name: s.reason for s in p.steps}
    assert reasons["01_count"] == "cached"
    assert "steps=6->2" in reasons["03_slow"] and [s.name for s in p.steps if s.run] == ["03_slow"]


def test_until_only_force(env):
    frames, store, log = env
    run_toy(frames, store, until="double")
    assert ran(log) == ["01_count", "02_double"]
    log.unlink()
    with pytest.raises(DshgsError, match="not cached"):
        plan(load_pipeline(TOY), str(frames), store, name="toy", only="03_slow", sets=["count.scale=5"])
    run_toy(frames, store, only="03_slow")
    assert ran(log) == ["03_slow"]
    log.unlink()
    run_toy(frames, store, force=["02_double"])
    assert ran(log) == ["02_double"]  # its key did not change, so dependents stay cached
    log.unlink()
    run_toy(frames, store, force=["all"])
    assert ran(log) == ["01_count", "02_double", "03_slow"]


def test_tampered_artifact_is_detected_and_recomputed(env):
    frames, store, log = env
    steps = run_toy(frames, store)
    f = store.artifact("toy", "02_double", steps["02_double"].key) / "double.json"
    f.write_text('{"n": 7}')  # same size: only the hash can tell
    p, _ = plan(load_pipeline(TOY), str(frames), store, name="toy")
    assert "sha256 mismatch" in p.step("02_double").reason
    log.unlink()
    run_toy(frames, store)
    assert ran(log) == ["02_double"]
    assert json.loads(f.read_text()) == {"n": 6}
    assert list(f.parent.parent.glob(".corrupt-*"))  # the damaged one is kept aside


def _cli(args, env=None):
    return subprocess.Popen([sys.executable, "-m", "dshgs.cli", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_sigkill_mid_stage_leaves_nothing_complete_and_resumes(env, tmp_path):
    frames, store, log = env
    args = ["run", str(frames), "--name", "toy", "--config", str(TOY), "--artifacts", str(store.root),
            "--set", "slow.steps=40", "--set", "slow.sleep=0.1", "--no-progress"]
    proc = _cli(args, env=dict(os.environ))
    stage_dir = store.root / "toy" / "03_slow"
    deadline = time.time() + 120
    while time.time() < deadline:
        cks = list(stage_dir.glob(".work-*/.checkpoint/ckpt.pt"))
        if cks:
            import torch
            try:
                if torch.load(cks[0], weights_only=True)["step"] >= 5:
                    break
            except Exception:
                pass
        time.sleep(0.1)
    else:
        proc.kill()
        pytest.fail("stage never checkpointed")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not [d for d in stage_dir.iterdir() if not d.name.startswith(".")], "no complete-looking artifact"
    out = subprocess.run([sys.executable, "-m", "dshgs.cli", *args], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    done = [d for d in stage_dir.iterdir() if not d.name.startswith(".")]
    assert len(done) == 1
    res = json.loads((done[0] / "result.json").read_text())
    assert res["resumed_from"] >= 5
    assert res["sum"] == 6 * sum(range(1, 41))  # same answer as an uninterrupted run
    assert not (done[0] / ".checkpoint").exists()


def test_two_concurrent_runs_compute_each_key_once(env):
    frames, store, log = env
    args = ["run", str(frames), "--name", "toy", "--config", str(TOY), "--artifacts", str(store.root),
            "--set", "count.sleep=1.5", "--no-progress"]
    a, b = _cli(args, env=dict(os.environ)), _cli(args, env=dict(os.environ))
    outs = [p.communicate(timeout=180)[0] for p in (a, b)]
    assert a.returncode == 0 and b.returncode == 0, outs
    assert sorted(ran(log)) == ["01_count", "02_double", "03_slow"]
    keys = [json.loads((store.root / "toy" / "latest.json").read_text())["keys"]]
    assert keys[0]["03_slow"]


def test_config_errors_name_the_problem(tmp_path, tiny_frames):
    import shutil

    cfg_dir = tmp_path / "cfg"
    shutil.copytree(TOY.parent, cfg_dir)
    cfg = cfg_dir / "pipeline.yaml"
    text = cfg.read_text()
    for bad, match in [
        (text.replace("params: {scale: 1}", "params: {scael: 1}"), "unknown param 'scael'"),
        (text.replace("params: {scale: 1}", "params: {scale: one}"), "must be int"),
        (text + "\nbogus: 1\n", "unknown key"),
        (text.replace("02_double:\n    needs: [01_count]", "02_double:\n    needs: [01_cont]"), "01_cont"),
        (text.replace("paper: {03_slow: {steps: 12}}", "paper: {04_nope: {steps: 12}}"), "unknown stage '04_nope'"),
    ]:
        cfg.write_text(bad)
        with pytest.raises(DshgsError, match=match):
            load_pipeline(cfg)
    cfg.write_text(text)
    pipe = load_pipeline(cfg)
    store = Store(tmp_path / "a")
    with pytest.raises(DshgsError, match="has no param 'nope'"):
        plan(pipe, str(tiny_frames), store, sets=["slow.nope=1"])
    with pytest.raises(DshgsError, match="not allowed"):
        plan(pipe, str(tiny_frames), store, name="../x")
    with pytest.raises(DshgsError, match="no such file"):
        plan(pipe, str(tmp_path / "missing"), store)
    assert not (tmp_path / "a").exists(), "nothing may be written to the store on bad input"


def test_dataset_names_and_profiles(tmp_path, tiny_frames, monkeypatch):
    monkeypatch.setenv("TOY_FRAMES", str(tiny_frames))
    pipe = load_pipeline(TOY)
    store = Store(tmp_path / "a")
    p, _ = plan(pipe, "toy-set", store, profile="paper")
    assert p.dataset == "toy-set" and p.step("03_slow").params["steps"] == 12
    assert p.source_path == tiny_frames
