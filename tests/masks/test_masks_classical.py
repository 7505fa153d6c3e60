"""The classical (no weights) mask backend: object-level, tracked regions."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from dshgs.errors import DshgsError
from dshgs.masks import get_backend, load_frames


def pan_scene(T=8, W=192, H=128, seed=0):
    """A panning camera over a blotchy background (2 px/frame) and a red box moving its own way.
    Returns frames (uint8 RGB) and the box's GT masks."""
    rng = np.random.default_rng(seed)
    big = cv2.resize(rng.uniform(0, 1, (4, 7, 3)).astype(np.float32), (W + 64, H),
                     interpolation=cv2.INTER_CUBIC)
    big = np.clip(0.2 + 0.5 * big, 0, 1)
    frames, gts = [], []
    for t in range(T):
        img = big[:, 2 * t:2 * t + W].copy()
        gt = np.zeros((H, W), bool)
        x0, y0 = 40 + 5 * t, 40 + 2 * t
        gt[y0:y0 + 34, x0:x0 + 30] = True
        img[gt] = (0.9, 0.1, 0.1)
        frames.append((img * 255).round().astype(np.uint8))
        gts.append(gt)
    return frames, gts


def test_moving_box_is_one_stable_instance():
    frames, gts = pan_scene()
    res = get_backend("classical", region_size=10).run(frames)
    assert res.ids.shape == (8, 128, 192) and res.ids.dtype == np.uint32
    main = []
    for t, gt in enumerate(gts):
        u, c = np.unique(res.ids[t][gt], return_counts=True)
        k = u[np.argmax(c)]
        main.append(int(k))
        m = res.ids[t] == k
        iou = (m & gt).sum() / (m | gt).sum()
        assert iou > 0.85, (t, iou)
    assert len(set(main)) == 1  # the same id on every frame
    inst = {d["id"]: d for d in res.instances}[main[0]]
    assert inst["first"] == 0 and inst["last"] == 7
    assert inst["area"]["3"] == int((res.ids[3] == main[0]).sum())
    # grouped, not pixel noise: at most half the ~240 SLIC superpixels of a frame (known weakness:
    # the count creeps up over time, 62 -> 98 here, as the temporal prior keeps old boundaries)
    assert all(2 <= len(np.unique(res.ids[t])) <= 120 for t in range(8)), [len(np.unique(i)) for i in res.ids]


def test_bad_input_is_a_clear_error():
    frames, _ = pan_scene(T=3)
    be = get_backend("classical")
    with pytest.raises(DshgsError, match="only 1 frame"):
        be.run(frames[:1])
    with pytest.raises(DshgsError, match="all frames must have one size"):
        be.run([frames[0], frames[1][:-2]])
    res = be.run([np.zeros((64, 64, 3), np.uint8)] * 3)  # blank video: no instances (the stage errors)
    assert res.instances == [] and not res.ids.any()
    with pytest.raises(DshgsError, match="unknown param"):
        get_backend("classical", regionsize=3)


def test_davis_clip_oracle_iou():
    """blackswan, 12 frames at max_side 480: the swan is covered by instances that stay on it."""
    data = Path(os.environ.get("DSHGS_DATA", Path(__file__).resolve().parents[2].parent / "shared" / "data"))
    clip = data / "davis" / "blackswan"
    if not clip.is_dir():
        pytest.skip(f"DAVIS data not found at {clip} (set DSHGS_DATA)")
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    from eval_masks_davis import oracle_scores

    fr = load_frames(sorted((clip / "frames").glob("*.jpg"))[:12], 480)
    h, w = fr[0].shape[:2]
    gt = np.stack([cv2.resize(cv2.imread(str(p), 0), (w, h), interpolation=cv2.INTER_NEAREST) > 127
                   for p in sorted((clip / "masks").glob("*.png"))[:12]])
    s = oracle_scores(get_backend("classical").run(fr).ids, gt)
    assert s["oracle_iou"] > 0.75 and s["id_switch_rate"] <= 0.1, s


def test_oracle_scores_by_hand():
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    from eval_masks_davis import oracle_scores

    gt = np.zeros((2, 4, 4), bool)
    gt[:, :2, :2] = True
    ids = np.zeros((2, 4, 4), np.uint32)
    ids[0, :2, :2] = 1           # exact on frame 0
    ids[1, :2, :1] = 1           # half on frame 1 ...
    ids[1, :2, 1:] = 2           # ... instance 2 is 2/6 inside GT: not chosen
    s = oracle_scores(ids, gt)
    assert np.isclose(s["oracle_iou"], (1 + 2 / 4) / 2)
    assert s["id_switch_rate"] == 0.0 and s["chosen_instances"] == 1
