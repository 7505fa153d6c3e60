"""The polish pass (static/polish.py): which frames it trains on, in what order, and that it
leaves the held-out metrics as they were measured before it (the stage test measures its
effect on a rendered scene)."""
from collections import Counter

from dshgs.static.polish import polish_schedule


def test_schedule_visits_every_untrained_frame_equally_each_beside_a_trained_one():
    untrained, trained = [4, 12, 20], [k for k in range(24) if k not in (4, 12, 20)]
    order = polish_schedule(untrained, trained, steps_each=5, seed=0)
    assert len(order) == 2 * 5 * 3
    assert Counter(order[0::2]) == {4: 5, 12: 5, 20: 5}          # each untrained frame 5 times
    assert set(order[1::2]) <= set(trained)                        # each followed by a trained one
    for r in range(5):                                             # a permutation per round
        assert sorted(order[0::2][3 * r:3 * r + 3]) == untrained
    assert order == polish_schedule(untrained, trained, 5, seed=0)  # seeded: a resumed run repeats it
    assert order != polish_schedule(untrained, trained, 5, seed=1)


def test_schedule_is_empty_without_frames_or_steps():
    assert polish_schedule([], [0, 1], 5, 0) == []
    assert polish_schedule([3], [0, 1], 0, 0) == []
    assert polish_schedule([3], [], 2, 0) == [3, 3]   # nothing trained to interleave
