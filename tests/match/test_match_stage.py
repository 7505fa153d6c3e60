"""stages/02_roma run on a tiny source written by the test: files, formats, params."""
import json
import logging

import cv2
import numpy as np
import pytest

from dshgs.errors import DshgsError
from dshgs.match import read_pair
from dshgs.pipeline.loader import load_stage
from dshgs.stage import Context

from conftest import REPO

STAGE = load_stage(REPO / "stages" / "02_roma")


def make_source(tmp_path, frames=7, step=(2, 1), size=(120, 90)):
    """Frames of one texture shifted by `step` px per frame: frame t matches frame s at
    x + (s - t) * step exactly."""
    w, h = size
    rng = np.random.default_rng(0)
    base = rng.uniform(0, 1, (h // 3 + 20, w // 3 + 20, 3)).astype(np.float32)
    big = cv2.GaussianBlur(cv2.resize(base, (3 * base.shape[1], 3 * base.shape[0]),
                                      interpolation=cv2.INTER_CUBIC), (0, 0), 1.0)
    big = (np.clip(big, 0, 1) * 255).astype(np.uint8)
    src = tmp_path / "source"
    (src / "frames").mkdir(parents=True)
    for t in range(frames):
        x0, y0 = 40 - t * step[0], 30 - t * step[1]
        cv2.imwrite(str(src / "frames" / f"{t:05d}.png"), big[y0:y0 + h, x0:x0 + w, ::-1])
    K = [[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]]
    (src / "camera.json").write_text(json.dumps({"width": w, "height": h, "fps": 10.0, "K": K,
                                                 "K_source": "guess", "world_to_camera": None}))
    return src


def run(tmp_path, src, **params):
    p = dict(STAGE.params)
    p.update(params)
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    ctx = Context(out=out, inputs={"source": src}, params=p, show_progress=False,
                  log=logging.getLogger("test.02_roma"))
    return STAGE.run(ctx), out


def test_params_schema():
    assert STAGE.inputs == ["source"]
    assert set(STAGE.outputs) == {"pairs/", "pairs.json", "matches.png"}
    assert STAGE.params["backend"] == "auto" and STAGE.params["roma_weights"] == ""
    assert isinstance(STAGE.params["fb_sigma"], float) and STAGE.params["delta"] == "auto"


def test_delta_auto_follows_the_image_motion(tmp_path, caplog):
    """The source shifts sqrt(2^2 + 1) = 2.24 px per frame on a 120 px side (1.86 %): a target
    of 4 % of the side is round(4 / 1.86) = 2 frames, 8 % is 4, and delta_max caps it."""
    src = make_source(tmp_path, frames=7)
    caplog.set_level(logging.INFO, logger="test.02_roma")
    counts, out = run(tmp_path, src, delta="auto", delta_target=0.04, num_matches=300)
    assert abs(counts["motion_per_frame"] - np.hypot(2, 1) / 120) < 0.002
    assert counts["delta"] == 2 and json.loads((out / "pairs.json").read_text())["delta"] == 2
    assert "delta auto" in caplog.text and "-> delta=2" in caplog.text
    (tmp_path / "b").mkdir()
    assert run(tmp_path / "b", src, delta="auto", delta_target=0.08, num_matches=300)[0]["delta"] == 4
    (tmp_path / "c").mkdir()
    assert run(tmp_path / "c", src, delta="auto", delta_target=0.08, delta_max=3,
               num_matches=300)[0]["delta"] == 3


def test_delta_cap_grows_with_a_slow_long_clip():
    """With delta_span 0.1 (the default): a camera moving 0.04 % of the side per frame needs
    round(3 / 0.04) = 75 frames for a 3 % pair: a 600-frame clip may take up to 0.1 x 599 = 59, a 40-frame clip stays at delta_max 5,
    a 90-frame clip moving 0.437 % per frame gets round(6.9) = 7 (cap 8), a still camera
    delta_max whatever the length, and so does a camera too slow to move half the target
    (1.5 %) within the span (0.02 % x 8 frames = 0.16 %: DAVIS breakdance)."""
    from dshgs.match.delta import delta_for_step

    span = {"delta_span": 0.1}
    assert delta_for_step(600, 0.0004, **span) == 59
    assert delta_for_step(600, 0.0004) == 59  # the default
    assert delta_for_step(600, 0.0004, delta_span=0.0) == 5  # off
    assert delta_for_step(40, 0.0004, **span) == 5
    assert delta_for_step(90, 0.00437, **span) == 7
    assert delta_for_step(90, 0.02, **span) == 2  # a fast camera is not pushed to the cap
    assert delta_for_step(600, 0.0, **span) == 5 and delta_for_step(3, 0.0, **span) == 2
    assert delta_for_step(84, 0.0002, **span) == 5
    assert delta_for_step(600, 0.00026, **span) == 59 and delta_for_step(600, 0.00025, **span) == 5


def test_a_long_delta_is_chained_in_hops_that_move_chain_step():
    """Beyond delta_max the chain's steps are hops of round(chain_step / step) frames and Δt a
    whole number of them: the 600-frame courtyard (0.037 % per frame, Δt 59) in 2 hops of 27;
    DAVIS camel (0.437 %, Δt 7) in 3 hops of 2. Within delta_max, or a still camera: steps of
    one frame; a hop never exceeds Δt (a single direct flow)."""
    from dshgs.match.delta import hop_for

    assert hop_for(59, 0.00037) == (54, 27)
    assert hop_for(7, 0.00437) == (6, 2)
    assert hop_for(5, 0.0004) == (5, 1) and hop_for(3, 0.001) == (3, 1)
    assert hop_for(59, 0.0) == (59, 1)
    assert hop_for(8, 0.0001) == (8, 8)
    assert hop_for(59, 0.00037, delta_max=60) == (59, 1)


def test_stage_chains_a_slow_clips_long_delta_in_hops(tmp_path, caplog):
    """1 px a frame on a 120 px side (0.83 %): a target of 8 % is Δt 10, beyond delta_max 2, so
    it is chained in hops of round(2 % / 0.83 %) = 2 frames; the matches still move 10 px, and
    pairs.json says hop 2."""
    src = make_source(tmp_path, frames=12, step=(1, 0))
    caplog.set_level(logging.INFO, logger="test.02_roma")
    counts, out = run(tmp_path, src, delta="auto", delta_target=0.08, delta_max=2, delta_span=1.0,
                      chain_step=0.02, num_matches=300)
    meta = json.loads((out / "pairs.json").read_text())
    assert counts["delta"] == 10 and meta["delta"] == 10 and meta["hop"] == 2 and counts["hop"] == 2
    assert "chained in hops of 2 frames" in caplog.text
    res, i, j = read_pair(out / "pairs" / "00000_00010.npz")
    d = res.ptsB - res.ptsA
    assert np.allclose(np.median(d, axis=0), [10.0, 0.0], atol=0.15), np.median(d, axis=0)


def test_delta_auto_on_a_still_camera_takes_delta_max(tmp_path):
    src = make_source(tmp_path, frames=5, step=(0, 0))
    counts, _ = run(tmp_path, src, delta="auto", delta_max=3, num_matches=300)
    assert counts["motion_per_frame"] < 1e-3 and counts["delta"] == 3


@pytest.mark.parametrize("bad", [{"delta": 0}, {"delta": "fast"}, {"delta": 1.5},
                                 {"delta_target": 0.0}, {"delta_max": 0},
                                 {"delta_span": 1.5}])
def test_delta_params_are_checked(bad):
    with pytest.raises(DshgsError, match="02_roma param delta"):
        STAGE.check_params({**STAGE.params, **bad})


@pytest.mark.parametrize("mode", ["dense", "sparse"])
def test_stage_writes_pairs_in_the_agreed_format(tmp_path, mode):
    src = make_source(tmp_path)
    counts, out = run(tmp_path, src, mode=mode, delta=3, stride=2, num_matches=800)
    info = json.loads((out / "pairs.json").read_text())
    assert info["pairs"] == [[0, 3], [2, 5]] and info["delta"] == 3 and info["stride"] == 2
    assert info["backend"] == ("dense" if mode == "dense" else "sift")
    assert counts["pairs"] == 2 and counts["backend"] == info["backend"]
    assert sorted(p.name for p in (out / "pairs").iterdir()) == ["00000_00003.npz",
                                                                 "00002_00005.npz"]
    assert (out / "matches.png").stat().st_size > 0
    for name, (i, j) in [("00000_00003.npz", (0, 3)), ("00002_00005.npz", (2, 5))]:
        res, i2, j2 = read_pair(out / "pairs" / name)
        assert (i2, j2) == (i, j)
        assert res.ptsA.dtype == np.float32 and res.certainty.dtype == np.float32
        assert len(res) >= (700 if mode == "dense" else 20)
        d = res.ptsB - res.ptsA - np.array([2.0, 1.0]) * (j - i)
        assert np.median(np.linalg.norm(d, axis=1)) < 0.2
        z = np.load(out / "pairs" / name)
        if mode == "dense":
            assert z["warp"].shape == (90, 120, 2) and z["warp_certainty"].shape == (90, 120)
        else:
            assert "warp" not in z.files


def test_stage_is_deterministic_and_clamps_delta(tmp_path, caplog):
    src = make_source(tmp_path, frames=4)
    caplog.set_level(logging.INFO, logger="test.02_roma")
    counts, out = run(tmp_path, src, delta=10, num_matches=300)
    assert counts["delta"] == 3 and counts["pairs"] == 1
    assert "using delta=3" in caplog.text and "matcher dense" in caplog.text
    a = np.load(out / "pairs" / "00000_00003.npz")["ptsA"]
    (tmp_path / "again").mkdir()
    _, out2 = run(tmp_path / "again", src, delta=10, num_matches=300)
    np.testing.assert_array_equal(np.load(out2 / "pairs" / "00000_00003.npz")["ptsA"], a)


def test_stage_errors(tmp_path):
    src = make_source(tmp_path, frames=1)
    with pytest.raises(DshgsError, match="at least 2"):
        run(tmp_path, src)
    src2 = make_source(tmp_path / "b", frames=3)
    with pytest.raises(DshgsError, match="roma_weights is not set"):
        run(tmp_path / "b", src2, backend="roma")
