"""Dynamic labels carried along the matches (dshgs.motion.twoview.propagate), on hand-made frames."""
import numpy as np

from dshgs.motion.twoview.propagate import propagate

H, W = 40, 60


def _frames():
    """Three frames; instance 5 is the mover in frames 0 and 2, instance 7 in frame 1 (an id
    switch), instance 1 the background. Frame 1's mover was called static."""
    ids = [np.ones((H, W), np.uint32) for _ in range(3)]
    ids[0][10:20, 10:20] = 5
    ids[1][10:20, 14:24] = 7
    ids[2][10:20, 18:28] = 5
    masks = [ids[0] == 5, np.zeros((H, W), bool), ids[2] == 5]
    return ids, masks


def _links(n=400, seed=0):
    """Matches 0->1 and 1->2: the mover shifts 4 px right per frame, the background not."""
    rng = np.random.default_rng(seed)
    out = []
    for i in (0, 1):
        a = np.c_[rng.uniform(0, W, n), rng.uniform(0, H, n)]
        on = (a[:, 0] >= 10 + 4 * i) & (a[:, 0] < 20 + 4 * i) & (a[:, 1] >= 10) & (a[:, 1] < 20)
        b = a.copy()
        b[on, 0] += 4
        out.append((i, i + 1, a, b))
    return out


def test_a_mover_called_static_in_one_frame_is_recovered_there_only():
    ids, masks = _frames()
    new, added = propagate(masks, _links(), ids, (1.0, 1.0))
    assert added == 1
    np.testing.assert_array_equal(new[1], ids[1] == 7)   # the whole instance, nothing else
    np.testing.assert_array_equal(new[0], masks[0])       # already dynamic: unchanged
    np.testing.assert_array_equal(new[2], masks[2])


def test_too_few_votes_or_a_minority_change_nothing():
    ids, masks = _frames()
    new, added = propagate(masks, _links(n=20), ids, (1.0, 1.0), min_votes=50)
    assert added == 0 and not new[1].any()
    # the background receives a few dynamic votes (matches near the mover), far from half
    new, _ = propagate(masks, _links(), ids, (1.0, 1.0))
    assert not (new[1] & (ids[1] == 1)).any()


def test_nothing_dynamic_stays_nothing():
    ids, _ = _frames()
    none = [np.zeros((H, W), bool)] * 3
    new, added = propagate(none, _links(), ids, (1.0, 1.0))
    assert added == 0 and not any(m.any() for m in new)
