"""Crash at any moment, short version (bench/crash_harness.py is the long one): `dshgs run`
in a subprocess is SIGKILLed at chosen points, re-run, killed again, ...; after every kill
no folder under a key name lacks a sound manifest and nothing complete was lost, and the
final results equal an uninterrupted run's, bitwise (03_classify: equal apart from the
seconds it records)."""
from __future__ import annotations

import json
import os

import pytest

from reliability_helpers import PIPELINE, TOY, check_store, complete_artifacts, harness

TOY_SETS = ["--set", "slow.steps=12", "--set", "slow.sleep=0.05", "--set", "count.sleep=0.4"]


def _reference(source, store, config, sets, until=None):
    """An uninterrupted run, in-process."""
    from dshgs.pipeline import Store, execute, load_pipeline, plan

    sets = [sets[i + 1] for i in range(0, len(sets), 2)]
    p, src = plan(load_pipeline(config), str(source), Store(store), name="crash", sets=sets, until=until)
    execute(p, src, Store(store), progress=False)


def _chain(specs, args, store, env):
    """Each spec in a fresh process on `store`; the invariants after every kill."""
    seen = []
    before = complete_artifacts(store)
    for spec in specs:
        r = harness.run_child(spec, args, env=env, timeout=300)
        assert r["killed"], f"kill point {spec} was not reached (rc {r['rc']}):\n{r['tail']}"
        after = complete_artifacts(store)
        assert check_store(store) == [], (spec, check_store(store))
        assert harness.nothing_lost(before, after) == [], spec
        seen.append((spec, r, sorted("/".join(k[1:]) for k in set(after) - set(before))))
        before = after
    final = harness.run_child({"event": "none"}, args, env=env, timeout=300)
    assert final["rc"] == 0, final["tail"]
    assert check_store(store) == []
    return seen, final


def test_toy_pipeline_survives_kills_everywhere(tmp_path, tiny_frames):
    """7 kill points over every toy stage, the checkpointed loop and latest.json."""
    store, ref = tmp_path / "store", tmp_path / "ref"
    env = dict(os.environ, TOY_LOG=str(tmp_path / "toy.log"))
    args = ["run", str(tiny_frames), "--name", "crash", "--config", str(TOY), "--artifacts", str(store),
            "--no-progress", "--device", "cpu", *TOY_SETS]
    specs = [
        {"stage": "source", "event": "replace", "n": 2, "when": "before"},  # a frame's temp file, not renamed
        {"stage": "01_count", "event": "time", "seconds": 0.2, "when": "before"},  # in its sleep, else at its rename
        {"stage": "01_count", "event": "rename", "when": "after"},  # complete; digest cache not saved
        {"stage": "03_slow", "event": "replace", "n": 3, "when": "after"},  # mid-loop, 3 checkpoints saved
        {"stage": "03_slow", "event": "replace", "n": 2, "when": "before"},  # a torn checkpoint, resumed run
        {"stage": "03_slow", "event": "manifest", "when": "after"},  # manifest in place, folder not renamed
        {"stage": "end", "event": "latest", "nth": 2, "when": "before"},  # the final latest.json, torn
    ]
    seen, final = _chain(specs, args, store, env)
    # what each run completed before it was killed: a stage completes only in the run after
    # its last kill point, and nothing is ever completed twice (nothing_lost in _chain)
    k = {stage: f"{stage}/{_key(store, stage)}" for stage in ("00_source", "01_count", "02_double", "03_slow")}
    assert [c for _, _, c in seen] == [[], [k["00_source"]], [k["01_count"]], [k["02_double"]], [], [],
                                       [k["03_slow"]]]
    # the resumed run really resumed (the checkpoint survived the SIGKILL)
    assert any("resuming from checkpoint" in line for line in seen[4][1]["lines"]), seen[4][1]["tail"]
    _reference(tiny_frames, ref, TOY, TOY_SETS)
    cmp = harness.compare_stages(harness.stage_files(ref, "crash"), harness.stage_files(store, "crash"))
    assert all(v["same_key"] and v["bitwise"] for v in cmp.values()), cmp
    res = json.loads((store / "crash" / "03_slow" / _key(store, "03_slow") / "result.json").read_text())
    assert res["sum"] == 6 * sum(range(1, 13))
    assert not list((store / "crash").glob("*/.old-*")) and not list((store / "crash").glob("*/.corrupt-*"))
    assert json.loads((store / "crash" / "latest.json").read_text())["keys"]["03_slow"] == _key(store, "03_slow")


def _key(store, stage):
    keys = [k for (_, s, k) in complete_artifacts(store) if s == stage]
    return keys[0] if keys else "?"


@pytest.fixture(scope="module")
def tripod(tmp_path_factory):
    from dshgs.synth import generate

    return generate("tripod", tmp_path_factory.mktemp("scene") / "tripod", frames=5, size=(64, 36), progress=False)


def test_real_first_stages_survive_kills_and_match_bitwise(tmp_path, tripod):
    """The real pipeline's source, 01_sam2 and 02_roma on a tiny synthetic scene: a kill in
    each stage (a torn write, the manifest/rename window), the same bytes in the end."""
    store, ref = tmp_path / "store", tmp_path / "ref"
    args = ["run", str(tripod), "--name", "crash", "--config", str(PIPELINE), "--artifacts", str(store),
            "--no-progress", "--until", "03_classify", "--device", "cpu"]
    specs = [
        {"stage": "source", "event": "replace", "n": 3, "when": "before"},
        {"stage": "01_sam2", "event": "replace", "n": 2, "when": "before"},  # the second id map, torn
        {"stage": "01_sam2", "event": "rename", "when": "after"},
        {"stage": "02_roma", "event": "replace", "n": 1, "when": "after"},  # one pair written
        {"stage": "03_classify", "event": "manifest", "when": "before"},
    ]
    _chain(specs, args, store, dict(os.environ))
    _reference(tripod, ref, PIPELINE, [], until="03_classify")
    a, b = harness.stage_files(ref, "crash"), harness.stage_files(store, "crash")
    assert set(a) == {"00_source", "01_sam2", "02_roma", "03_classify"}
    cmp = harness.compare_stages(a, b)
    # bitwise, or (03_classify's pairs.json records seconds per pair) equal apart from timings
    assert all(v["ok"] for v in cmp.values()), cmp
    assert all(v["bitwise"] for s, v in cmp.items() if s != "03_classify"), cmp


def test_sfm_killed_and_resumed_is_bitwise_identical(tmp_path):
    """04_sfm is deterministic (one COLMAP thread, fixed seeds, ids in frame order, timings
    only in the manifest): killed in the middle of writing its outputs and again just before
    its manifest, the re-run's files are the same bytes as an uninterrupted run's."""
    from dshgs.synth import generate

    tripod = generate("tripod", tmp_path / "tripod", frames=8, size=(128, 72), progress=False)  # SfM needs this much
    store, ref = tmp_path / "store", tmp_path / "ref"
    args = ["run", str(tripod), "--name", "crash", "--config", str(PIPELINE), "--artifacts", str(store),
            "--no-progress", "--until", "04_sfm", "--device", "cpu"]
    specs = [
        {"stage": "04_sfm", "event": "replace", "n": 1, "when": "after"},   # part of its outputs written
        {"stage": "04_sfm", "event": "manifest", "when": "before"},
    ]
    _chain(specs, args, store, dict(os.environ))
    _reference(tripod, ref, PIPELINE, [], until="04_sfm")
    a, b = harness.stage_files(ref, "crash"), harness.stage_files(store, "crash")
    cmp = harness.compare_stages(a, b)
    assert cmp["04_sfm"]["same_key"] and cmp["04_sfm"]["bitwise"], cmp["04_sfm"]


def test_a_crashed_work_folder_is_never_mistaken_for_an_artifact(tmp_path, tiny_frames):
    """Kill right before the rename (everything written, manifest included): the work
    folder is dot-prefixed, `plan` says "no artifact yet", and the re-run redoes the stage."""
    from dshgs.pipeline import Store, load_pipeline, plan

    store = tmp_path / "store"
    args = ["run", str(tiny_frames), "--name", "crash", "--config", str(TOY), "--artifacts", str(store),
            "--no-progress", "--until", "count", "--device", "cpu"]
    r = harness.run_child({"stage": "01_count", "event": "rename", "when": "before"}, args, timeout=300)
    assert r["killed"]
    work = list((store / "crash" / "01_count").glob(".work-*"))
    assert len(work) == 1 and (work[0] / "manifest.json").is_file() and (work[0] / "count.json").is_file()
    assert not [k for k in complete_artifacts(store) if k[1] == "01_count"]
    p, _ = plan(load_pipeline(TOY), str(tiny_frames), Store(store), name="crash")
    assert p.step("01_count").reason == "no artifact yet" and p.step("source").cached
