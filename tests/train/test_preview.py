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
