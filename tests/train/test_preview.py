"""The anytime preview (train/preview.py): which frames, an atomic write, and its removal."""
import json

import numpy as np

from dshgs.train.preview import PREVIEW_DIR, Preview, preview_frames, read_preview


def test_preview_frames_spread_over_the_clip_ends_included():
    assert preview_frames(40, 4) == [0, 13, 26, 39]
    assert preview_frames(3, 4) == [0, 1, 2]           # a short clip: every frame once
    assert preview_frames(1, 4) == [0]
    assert preview_frames(0, 4) == [] and preview_frames(10, 0) == []


def test_preview_is_written_once_whole_and_removed(tmp_path):
    p = Preview(tmp_path, "05_static", after_s=2.0)
    assert not p.due(1.9) and p.due(2.0)
    rgb = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    rgba = np.dstack([rgb, np.full((4, 5), 7, np.uint8)])
    where = p.write({"render": {"00000": rgb}, "foreground": {"00000": rgba}}, {"step": 12, "planned_steps": 99})
    assert where == tmp_path / PREVIEW_DIR and not p.due(10.0)  # once
    from dshgs import io
    np.testing.assert_array_equal(io.read_image(where / "render" / "00000.png"), rgb)
    got = io.read_rgba(where / "foreground" / "00000.png")
    np.testing.assert_array_equal(got[..., 3], 7)
    assert read_preview(tmp_path) == {"stage": "05_static", "step": 12, "planned_steps": 99}
    assert json.loads((where / "preview.json").read_text())["step"] == 12
    assert not any(f.name.startswith(".") for f in tmp_path.iterdir())  # no temporary folder left
    p.remove()
    assert not where.exists() and read_preview(tmp_path) is None
    assert not Preview(tmp_path, "x", after_s=0).due(1e9)  # 0 = off


def test_dshgs_status_lists_the_preview_of_a_stage_at_work(tmp_path):
    """cli._preview_lines: a stage not cached whose work folder holds a preview gets one line
    with its step, Gaussians, PSNR and folder; a cached stage or one without a preview none."""
    from types import SimpleNamespace

    from dshgs.cli import _preview_lines
    from dshgs.pipeline.store import Store

    store = Store(tmp_path)
    work = store.work_dir("demo", "05_static", "abc123")
    Preview(work, "05_static", 1.0).write({"render": {"00000": np.zeros((2, 2, 3), np.uint8)}},
                                          {"step": 40, "planned_steps": 3500, "seconds": 61.2,
                                           "gaussians": 5000, "heldout_psnr": 24.5})
    steps = [SimpleNamespace(name="04_sfm", key="k4", cached=True),
             SimpleNamespace(name="05_static", key="abc123", cached=False),
             SimpleNamespace(name="06_dynamic", key="k6", cached=False)]
    lines = _preview_lines(SimpleNamespace(steps=steps, dataset="demo"), store)
    assert lines == [f"05_static preview (step 40 of 3500, 61.2 s, 5000 Gaussians, 24.50 dB): {work / PREVIEW_DIR}"]
