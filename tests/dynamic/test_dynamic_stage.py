"""Stage 06 end to end on `dshgs synth` scenes, inputs made from ground truth (no stages 01-05).

The static model here is built from GT depth and background and fine-tuned briefly
(tests/dynamic_testscene.py), about 26-27 dB against the GT background at 128x72; the
thresholds below are therefore stated relative to it where the static layer bounds them.
bench/bench_dynamic.py runs the full-size check (>= 30 dB render, >= 28 dB background,
IoU >= 0.7) with stage 05's own trainer, and hybrid against all4d.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from dshgs import io
from dshgs.eval.score_export import evaluate
from dshgs.stage import Context

from dynamic_testscene import make_inputs
from stage_module import stage_module

torch.set_num_threads(1)


def _stage():
    return stage_module("06_dynamic")


def _run(inputs: dict, out: Path, **params) -> tuple[dict, dict]:
    st = _stage()
    p = dict(st.PARAMS)
    p.update(params)
    out.mkdir(parents=True)
    ctx = Context(out=out, inputs={k: inputs[k] for k in st.INPUTS if k in inputs}, params=p,
                  log=logging.getLogger("test06"), show_progress=False)
    counts = st.run(ctx)
    for rel in st.OUTPUTS:
        assert (out / rel).exists(), rel
    return counts, io.read_json(out / "metrics.json")


@pytest.fixture(scope="module")
def courtyard(tmp_path_factory) -> dict:
    return make_inputs(tmp_path_factory.mktemp("cy"), "courtyard", frames=12, size=(128, 72),
                       pixel_stride=3, finetune_iters=150)


def _static_only_psnr(inputs: dict, out: Path) -> tuple[float, float]:
    """PSNR of our background/ renders vs the GT background, and of the static layer alone
    (05's PLY through our loader) - the ceiling of the background figure."""
    gt = sorted((inputs["scene"] / "background").glob("*.png"))
    ours = sorted((out / "background").glob("*.png"))
    assert len(gt) == len(ours)
    ps = [10 * np.log10(1 / np.mean((io.read_image(a) / 255.0 - io.read_image(b) / 255.0) ** 2))
          for a, b in zip(gt, ours)]
    return float(np.mean(ps)), float(np.min(ps))


def test_courtyard_hybrid_decomposes_and_reconstructs(courtyard, tmp_path):
    counts, m = _run(courtyard, tmp_path / "out", iterations=300, refine_stop=250)
    r = evaluate(tmp_path / "out", courtyard["scene"])
    # the dynamic layer covers the moving boxes and little else
    assert r["foreground"]["J"] >= 0.7, r["foreground"]
    # inside the moving objects the composite is good; the static layer bounds the rest
    assert m["psnr_dynamic"] >= 27.0, m
    assert r["render"]["psnr"] >= r["background"]["psnr_static_input"] - 0.2, (r["render"], r["background"])
    assert r["background"]["psnr"] >= 25.0, r["background"]
    # counts: a few thousand 4D Gaussians, nothing left that is never visible
    assert 0 < counts["dynamic_gaussians"] <= 20000 and counts["dynamic_gaussians"] == m["dynamic_gaussians"]
    npz = io.read_npz(tmp_path / "out" / "dynamic.npz")
    n = counts["dynamic_gaussians"]
    assert npz["means4d"].shape == (n, 4) and npz["scales4d"].shape == (n, 4)
    assert npz["q_left"].shape == (n, 4) and npz["q_right"].shape == (n, 4)
    assert npz["opacity"].shape == (n,) and npz["sh"].shape == (n, 8, 3)  # degree 1 x 2 time bands
    assert int(npz["sh_degree"]) == 1 and int(npz["time_degree"]) == 1 and str(npz["mode"]) == "hybrid"
    assert int(npz["t1_frame"]) == 11 and str(npz["coords"]) == "normalized"
    # the written render is Eq. 7 of the written layers (8-bit rounding aside)
    for i in (0, 6, 11):
        name = f"{i:05d}.png"
        fg = io.read_rgba(tmp_path / "out" / "foreground" / name).astype(np.float64) / 255
        bg = io.read_image(tmp_path / "out" / "background" / name) / 255.0
        rd = io.read_image(tmp_path / "out" / "render" / name) / 255.0
        a = fg[..., 3:]
        assert np.abs(fg[..., :3] * a + (1 - a) * bg - rd).max() < 4 / 255 + 1e-9
    ck = torch.load(tmp_path / "out" / "checkpoint.pt", map_location="cpu", weights_only=True)
    assert ck["model"]["params"]["means"].shape == (n, 3)
    curves = io.read_json(tmp_path / "out" / "curves.json")
    first, last = np.mean(curves["loss"][:3]), np.mean(curves["loss"][-5:])  # one random frame each
    assert last < 0.85 * first, curves["loss"][::5]


def test_courtyard_gaussian_cap_follows_the_budget_rule(courtyard, tmp_path):
    # the cap starts at the initial count: every refinement wants more room than it has.
    # gain_db 100: every trend counts as stalled, so the cap grows once three readings are
    # in; gain_db -100: the error never stalls and the cap stays.
    common = dict(iterations=400, refine_start=50, refine_every=50, refine_stop=300, budget_start=1,
                  budget_growth=1.5)
    _, m = _run(courtyard, tmp_path / "grow", budget_gain_db=100.0, **common)
    trace, n0 = m["budget_trace"], m["initial_gaussians"]
    # refinements after refine_start, every 50, before refine_stop
    assert [t["step"] for t in trace] == [100, 150, 200, 250] and m["planned_steps"] == 400
    assert trace[0]["gain_db"] is None and not trace[0]["grew"] and trace[0]["cap"] == n0
    for t in trace:
        assert t["grew"] == (t["capped"] and t["gain_db"] is not None), trace
        assert t["gaussians"] <= t["cap"] <= m["gaussian_budget_ceiling"]
    assert any(t["grew"] for t in trace) and m["gaussian_budget"] == trace[-1]["cap"] > n0
    assert m["dynamic_gaussians"] > n0
    _, fixed = _run(courtyard, tmp_path / "fixed", budget_gain_db=-100.0, **common)
    assert fixed["gaussian_budget"] == n0 and fixed["dynamic_gaussians"] <= n0
    assert not any(t["grew"] for t in fixed["budget_trace"])


def test_courtyard_all4d_baseline_runs_without_static_model(courtyard, tmp_path):
    counts, m = _run(courtyard, tmp_path / "out", mode="all4d", iterations=40, refine_start=20,
                     refine_every=20, refine_stop=39)
    assert m["mode"] == "all4d" and m["static_gaussians"] == 0 and counts["dynamic_gaussians"] > 0
    bg = io.read_image(tmp_path / "out" / "background" / "00000.png")
    assert bg.max() == 0  # no static layer: black behind the 4D Gaussians
    assert m["psnr"] > 15.0  # 40 steps of plain 4DGS from the SfM points already draw the scene


def test_still_scene_has_no_4d_gaussians_and_no_training(tmp_path):
    inputs = make_inputs(tmp_path / "in", "still", frames=6, size=(96, 54), pixel_stride=3,
                         finetune_iters=0)
    assert not any(io.read_mask(f).any() for f in (inputs["03_classify"] / "masks").glob("*.png"))
    counts, m = _run(inputs, tmp_path / "out")
    assert counts["dynamic_gaussians"] == 0 and counts["train_seconds"] == 0.0
    assert m["trained"] is False and m["initial_gaussians"] == 0
    npz = io.read_npz(tmp_path / "out" / "dynamic.npz")
    assert npz["means4d"].shape == (0, 4) and npz["sh"].shape == (0, 8, 3)
    for i in range(6):
        name = f"{i:05d}.png"
        fg = io.read_rgba(tmp_path / "out" / "foreground" / name)
        assert fg[..., 3].max() == 0
        assert np.array_equal(io.read_image(tmp_path / "out" / "render" / name),
                              io.read_image(tmp_path / "out" / "background" / name))
    assert io.read_json(tmp_path / "out" / "curves.json") == {}
