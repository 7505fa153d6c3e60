"""Cache keys follow the code that runs: a library file used only by 05 makes 05 and 06
stale and nothing else; a README edit makes nothing stale; a param flipped back reuses;
`dshgs status` names the file whose change made a stage stale.

The real pipeline.yaml and stages are planned against a copy of the dshgs package (the
hashing root is monkeypatched to it), so editing files never touches the package that runs."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from dshgs.pipeline import Store, codehash, execute, load_pipeline, plan

REPO = Path(__file__).resolve().parents[2]
TOY = REPO / "tests" / "fixtures" / "toy"


@pytest.fixture
def pkg_copy(tmp_path, monkeypatch):
    """A copy of lib/dshgs as the hashing root; returns its folder."""
    root = tmp_path / "pkg" / "dshgs"
    shutil.copytree(codehash.package_dir(), root, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    monkeypatch.setattr(codehash, "package_dir", lambda: root)
    return root


@pytest.fixture
def real_pipeline(tmp_path, pkg_copy):
    """pipeline.yaml and stages/ copied beside each other (editable), the package copy as root."""
    shutil.copy(REPO / "pipeline.yaml", tmp_path / "pipeline.yaml")
    shutil.copytree(REPO / "stages", tmp_path / "stages", ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path / "pipeline.yaml"


def _keys(config: Path, source: Path, store: Path, sets=None) -> dict[str, str]:
    p, _ = plan(load_pipeline(config), str(source), Store(store), name="k", sets=sets)
    return {s.name: s.key for s in p.steps}


def _touch(path: Path, text: str = "\n# edited\n") -> None:
    path.write_text(path.read_text() + text)


def test_every_stage_hashes_the_library_it_imports_and_its_kernel_sources():
    files = {s.name: s.code_files for s in load_pipeline(REPO / "pipeline.yaml").stages.values()
             for s in [s.module]}
    assert "stage:05_static/stage.py" in files["05_static"]
    for stage in ("05_static", "06_dynamic"):   # the compiled rasterizer is code they run
        assert {"dshgs/raster/cpu_kernel.cpp", "dshgs/raster/kernel/composite_simd.h", "dshgs/raster/cpu_ext.py",
                "dshgs/__init__.py"} <= set(files[stage])
    assert "dshgs/raster/cpu_kernel.cpp" not in files["01_sam2"]
    assert "dshgs/sfm/colmap.py" in files["04_sfm"] and "dshgs/sfm/colmap.py" not in files["02_roma"]
    # backends picked by name at run time are all hashed (match.make_matcher uses import_module)
    assert {"dshgs/match/sift.py", "dshgs/match/dense.py", "dshgs/match/roma.py"} <= set(files["02_roma"])
    for stage, f in files.items():
        assert not [k for k in f if k.endswith(".md")], stage   # documentation is not code


def test_a_library_file_only_05_uses_makes_05_and_06_stale_and_nothing_else(real_pipeline, pkg_copy,
                                                                             tiny_frames, tmp_path):
    pipe = load_pipeline(real_pipeline)
    used = {name: set(spec.module.code_files) for name, spec in pipe.stages.items()}
    before_05 = set().union(*(used[s] for s in ("01_sam2", "02_roma", "03_classify", "04_sfm")))
    only_05 = sorted(f for f in used["05_static"] - before_05 if f.startswith("dshgs/") and f.endswith(".py"))
    assert "dshgs/static/train.py" in only_05
    k0 = _keys(real_pipeline, tiny_frames, tmp_path / "art")
    _touch(pkg_copy / "static" / "train.py")
    k1 = _keys(real_pipeline, tiny_frames, tmp_path / "art")
    assert [s for s in k0 if k0[s] != k1[s]] == ["05_static", "06_dynamic"]
    # a compiled kernel's source is code too
    _touch(pkg_copy / "raster" / "cpu_kernel.cpp", "\n// edited\n")
    k2 = _keys(real_pipeline, tiny_frames, tmp_path / "art")
    assert [s for s in k1 if k1[s] != k2[s]] == ["05_static", "06_dynamic"]
    # and so is a part it #includes
    _touch(pkg_copy / "raster" / "kernel" / "composite_simd.h", "\n// edited\n")
    k3 = _keys(real_pipeline, tiny_frames, tmp_path / "art")
    assert [s for s in k2 if k2[s] != k3[s]] == ["05_static", "06_dynamic"]


def test_readme_edits_make_nothing_stale_and_a_param_flipped_back_reuses(real_pipeline, pkg_copy,
                                                                         tiny_frames, tmp_path):
    k0 = _keys(real_pipeline, tiny_frames, tmp_path / "art")
    for readme in [*(real_pipeline.parent / "stages").glob("*/README.md"), pkg_copy / "raster" / "README.md"]:
        _touch(readme)
    assert _keys(real_pipeline, tiny_frames, tmp_path / "art") == k0
    k1 = _keys(real_pipeline, tiny_frames, tmp_path / "art", sets=["static.iterations=77"])
    assert [s for s in k0 if k0[s] != k1[s]] == ["05_static", "06_dynamic"]
    assert _keys(real_pipeline, tiny_frames, tmp_path / "art", sets=["static.iterations=4000"]) == k0


def test_status_names_the_library_file_whose_change_made_a_stage_stale(tmp_path, pkg_copy, tiny_frames):
    """A toy stage that imports dshgs.errors: run it, edit errors.py in the hashing root, and
    the plan's reason names that file (what `dshgs status` and `--dry-run` print)."""
    shutil.copy(TOY / "pipeline.yaml", tmp_path / "pipeline.yaml")
    shutil.copytree(TOY / "stages", tmp_path / "stages")
    stage = tmp_path / "stages" / "01_count" / "stage.py"
    stage.write_text(stage.read_text().replace("def run(ctx):", "def run(ctx):\n    from dshgs.errors import DshgsError  # noqa: F401"))
    config, store = tmp_path / "pipeline.yaml", Store(tmp_path / "art")
    p, src = plan(load_pipeline(config), str(tiny_frames), store, name="toy")
    execute(p, src, store, progress=False)
    p, _ = plan(load_pipeline(config), str(tiny_frames), store, name="toy")
    assert all(s.cached for s in p.steps)
    _touch(pkg_copy / "errors.py")
    p, _ = plan(load_pipeline(config), str(tiny_frames), store, name="toy")
    assert p.step("01_count").reason == "code changed: dshgs/errors.py"
    assert p.step("02_double").reason == "upstream changed: 01_count"
    # the stage's own README is documentation: no change
    _touch(pkg_copy / "errors.py", "")
    (tmp_path / "stages" / "01_count" / "README.md").write_text("notes\n")
    p2, _ = plan(load_pipeline(config), str(tiny_frames), store, name="toy")
    assert p2.step("01_count").key == p.step("01_count").key


def test_installing_the_isnet_model_changes_stage_01s_key(tmp_path, monkeypatch):
    """backend auto resolves to whatever is installed: 01's key follows that (key_params),
    so a classical result is not reused once the model is there, and other steps' keys
    change only through 01's."""
    from dshgs import synth
    from dshgs.masks import isnet_fetch

    scene = synth.generate("still", tmp_path / "scene", frames=3, size=(32, 18), progress=False)
    pipe = load_pipeline(Path(__file__).resolve().parents[2] / "pipeline.yaml")
    store = Store(tmp_path / "art")
    monkeypatch.setenv("DSHGS_MODELS", str(tmp_path / "models"))
    on = ["sam2.auto_isnet=true"]
    before = {s.name: s.key for s in plan(pipe, str(scene), store, sets=on)[0].steps}
    model = isnet_fetch.model_path("small")
    model.parent.mkdir(parents=True)
    model.write_bytes(b"a stand-in model")
    monkeypatch.setitem(isnet_fetch.MODELS["small"], "sha256", isnet_fetch.sha256_file(model))
    after = {s.name: s.key for s in plan(pipe, str(scene), store, sets=on)[0].steps}
    assert after["source"] == before["source"] and after["02_roma"] == before["02_roma"]
    assert after["01_sam2"] != before["01_sam2"] and after["03_classify"] != before["03_classify"]
    monkeypatch.setitem(isnet_fetch.MODELS["small"], "sha256", "0" * 64)  # not the pinned model
    assert {s.name: s.key for s in plan(pipe, str(scene), store, sets=on)[0].steps} == before
