"""The one contract (dshgs.stage.Context.call): the typed config an entry gets, params.json in
its artifact, and a later stage reading the params an upstream stage ran with (never its
defaults)."""
from __future__ import annotations

import json
import logging
from types import SimpleNamespace

import pytest

from dshgs import artifacts
from dshgs.errors import DshgsError
from dshgs.motion.twoview.config import ClassifyConfig
from dshgs.stage import Context


def test_call_hands_the_entry_a_checked_typed_config_and_records_it(tmp_path):
    seen = {}

    def entry(inputs, out, cfg, ctx):
        seen.update(inputs=inputs, out=out, cfg=cfg, ctx=ctx)
        return {"ok": 1}

    ctx = Context(out=tmp_path / "a", inputs={"source": tmp_path}, params={"tau_ratio": 0.25},
                  stage="03_classify")
    assert ctx.call(entry, ClassifyConfig) == {"ok": 1}
    assert seen["cfg"] == ClassifyConfig(tau_ratio=0.25) and seen["ctx"] is ctx
    assert seen["inputs"] == {"source": tmp_path} and seen["out"] == tmp_path / "a"
    on_disk = json.loads((tmp_path / "a" / "params.json").read_text())
    assert on_disk["tau_ratio"] == 0.25 and on_disk["criterion"] == "ratio"
    assert artifacts.stage_params(tmp_path / "a", ClassifyConfig, "03_classify") == ClassifyConfig(tau_ratio=0.25)

    bad = Context(out=tmp_path / "b", inputs={}, params={"tau_ratio": 2.0}, stage="03_classify")
    with pytest.raises(DshgsError, match=r"03_classify param tau_ratio=2.0 is out of range.*--set classify.tau_ratio"):
        bad.call(entry, ClassifyConfig)
    assert not (tmp_path / "b" / "params.json").exists()  # nothing written for a rejected config
    rule = Context(out=tmp_path / "c", inputs={}, params={"min_threshold_px": 2.0, "threshold_px": 1.0})
    with pytest.raises(DshgsError, match="min_threshold_px=2.0 exceeds threshold_px=1.0"):
        rule.call(entry, ClassifyConfig)


def test_stage_params_never_falls_back_to_the_defaults(tmp_path):
    with pytest.raises(DshgsError, match=r"params.json is missing.*re-run 03_classify"):
        artifacts.stage_params(tmp_path, ClassifyConfig, "03_classify")
    (tmp_path / "params.json").write_text(json.dumps({"no_such_param": 1}))
    with pytest.raises(DshgsError, match=r"not ClassifyConfig params.*re-run 03_classify"):
        artifacts.stage_params(tmp_path, ClassifyConfig, "03_classify")


def test_stage_04_judges_fine_regions_with_the_superpixels_03_ran_with(tmp_path, monkeypatch):
    """The bug this contract removes: 04 read 03's *defaults* for its fine candidates. Now it
    reads 03's params.json, whatever 03 was run with."""
    from dshgs.sfm import run as sfm_run
    from dshgs.sfm import verified
    from dshgs.sfm.config import SfmConfig

    src, a01, a02, a03 = (tmp_path / n for n in ("src", "01", "02", "03"))
    (src / "frames").mkdir(parents=True)
    (src / "camera.json").write_text(json.dumps({"width": 8, "height": 8, "K": None}))
    (a03 / "masks").mkdir(parents=True)
    artifacts.write_params(a03, ClassifyConfig(superpixel_px=7, window=2))
    monkeypatch.setattr(artifacts, "read_id_maps", lambda d: [])
    monkeypatch.setattr(artifacts, "read_pairs", lambda d: [])
    got = {}

    class Stop(Exception):
        pass

    def fake(frames, camera, cfg, work, dynamic_dir, id_maps, pairs, log, focal_init=None, regions=None):
        got["regions"] = regions
        raise Stop

    monkeypatch.setattr(verified, "reconstruct_verified", fake)
    inputs = {"source": src, "01_sam2": a01, "02_roma": a02, "03_classify": a03}
    ctx = SimpleNamespace(log=logging.getLogger("test"))
    with pytest.raises(Stop):
        sfm_run.run(inputs, tmp_path / "04", SfmConfig(verify_regions="fine"), ctx)
    assert got["regions"] == ClassifyConfig(superpixel_px=7, window=2)
    with pytest.raises(Stop):  # instance verdicts need no 03 params
        sfm_run.run(inputs, tmp_path / "04", SfmConfig(), ctx)
    assert got["regions"] is None
