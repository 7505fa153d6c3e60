"""The hold-out rule shared by 05 and 06 (lib/dshgs/train/holdout.py)."""
from dshgs.train.holdout import split_holdout


def test_one_in_every_mid_block_and_never_an_end_frame():
    ids = list(range(75))
    train, hold = split_holdout(ids, 8)
    assert [ids[k] for k in hold] == [4, 12, 20, 28, 36, 44, 52, 60, 68]
    assert 0 in train and 74 in train
    assert sorted(train + hold) == list(range(75))


def test_a_last_frame_on_the_rule_is_trained():
    ids = list(range(21))  # frame 20 is 4 mod 8 but ends the clip
    _, hold = split_holdout(ids, 8)
    assert [ids[k] for k in hold] == [4, 12]


def test_rule_reads_frame_indices_not_positions():
    ids = [0, 1, 2, 3, 5, 6, 7, 12, 13, 20, 30]  # frames 4 and others left out by SfM
    train, hold = split_holdout(ids, 8)
    assert [ids[k] for k in hold] == [12, 20]
    assert [ids[k] for k in train] == [0, 1, 2, 3, 5, 6, 7, 13, 30]


def test_off_and_too_few_training_frames():
    assert split_holdout(list(range(10)), 0) == (list(range(10)), [])
    assert split_holdout([0, 1, 2], 2) == ([0, 2], [1])
    assert split_holdout([0, 1], 2) == ([0, 1], [])   # an end frame is never held out
    assert split_holdout([1, 2, 3], 1) == ([0, 2], [1])
