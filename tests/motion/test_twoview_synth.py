"""Stage 01 (classical) -> 02 (dense DIS, chained) -> 03 (defaults, intrinsics unknown as
in a casual video: self-calibrated focal) on small `dshgs.synth` scenes: J of the dynamic
masks against the exact ground truth, and not one dynamic pixel on the still scene.
256x144, 24 frames, pairs (t, t+2) every 2nd frame (smaller scenes are measured by
bench/eval_classify_synth.py, see stages/03_classify/README.md)."""
import json

import cv2
import numpy as np
import pytest

from dshgs import synth

from dshgs.motion.twoview import classify_sequence  # noqa: E402
from dshgs.eval.metrics import jaccard  # noqa: E402
from dshgs.masks import get_backend, load_frames  # noqa: E402
from dshgs.match.dense import DenseFlowMatcher  # noqa: E402


def _run(scene, tmp_path):
    d = synth.generate(scene, tmp_path / scene, frames=24, size=(256, 144), seed=0)
    imgs = load_frames(sorted((d / "frames").glob("*.png")))
    cam = json.loads((d / "cameras.json").read_text())
    ids = get_backend("classical").run(imgs).ids
    m = DenseFlowMatcher()
    pairs = []
    for i in range(0, len(imgs) - 2, 2):
        r = m.match_in_sequence(i, i + 2, lambda t: imgs[t], seed=i)
        pairs.append({"i": i, "j": i + 2, "ptsA": r.ptsA, "ptsB": r.ptsB,
                      "certainty": r.certainty})
    res = classify_sequence(list(ids), pairs, None, K_known=False,
                            frame_size=(cam["width"], cam["height"]), image=lambda t: imgs[t])
    if scene == "courtyard":  # the self-calibrated focal is within 15 % of the true one
        assert res.focal["focal"] is not None
        assert abs(res.focal["focal"] / cam["K"][0][0] - 1) < 0.15, res.focal
    gts = [cv2.imread(str(d / "masks" / f"{t:05d}.png"), cv2.IMREAD_GRAYSCALE) > 127
           for t in range(len(imgs))]
    preds = [res.mask(t) for t in range(len(imgs))]
    return float(np.mean([jaccard(p, g) for p, g in zip(preds, gts)])), sum(int(p.sum()) for p in preds)


def test_courtyard_movers_found_and_still_scene_untouched(tmp_path):
    J, _ = _run("courtyard", tmp_path)
    assert J >= 0.80, f"courtyard J {J:.3f} (measured 0.857 with these settings)"
    _, dyn = _run("still", tmp_path)
    assert dyn == 0, f"{dyn} dynamic pixels on the still scene"


def test_a_clear_sky_in_a_still_scene_is_never_dynamic(tmp_path):
    """openair: the still scene under a flat, textureless sky (a quarter of each frame). Too
    few matches on the sky is no evidence of motion: not one dynamic pixel."""
    _, dyn = _run("openair", tmp_path)
    assert dyn == 0, f"{dyn} dynamic pixels on the open-air still scene"


@pytest.mark.parametrize("scene", ["openair", "still"])
def test_the_pipeline_calls_nothing_dynamic_in_a_still_scene(tmp_path, scene):
    """Issue 41: a still scene through the pipeline's own stages and profile (`dshgs synth`,
    then 01's classical instances, 02's dense matches at its own delta, 03 with the `cpu`
    profile of pipeline.yaml) at 256x144, 40 frames: not one dynamic pixel in 03's masks.
    Before: 204 (openair) and 6106 (still) px, from matches that are wrong, not from motion:
    a box face seen at a grazing angle (its texture squeezed into stripes, the matches slide
    along them across the epipolar lines: now judged across the image structure only) and
    the near floor at the bottom (matched a few px off where the image moves most, in one
    chained flow: now a threshold per motion bin, and evidence from two pairs with disjoint
    frame intervals). 384x216 gave 8553 / 14896 px in 03 and in 04's final masks."""
    from pathlib import Path

    from dshgs.pipeline import Store, execute, load_pipeline, plan

    d = synth.generate(scene, tmp_path / scene, frames=40, size=(256, 144), seed=0, progress=False)
    pipe = load_pipeline(Path(__file__).resolve().parents[2] / "pipeline.yaml")
    store = Store(tmp_path / "art")
    p, src = plan(pipe, str(d), store, name=scene, until="03_classify")
    execute(p, src, store, progress=False)
    masks = sorted((tmp_path / "art" / scene / "03_classify").glob("*/masks/*.png"))
    assert len(masks) == 40
    dyn = [int((cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) > 127).sum()) for f in masks]
    assert sum(dyn) == 0, f"{sum(dyn)} dynamic pixels on {scene} (per frame {dyn})"
