"""The hold-out rule both trainers use (mip-NeRF 360 / 3DGS): frames whose index is a
multiple of `every` are kept for evaluation and never trained on."""
from __future__ import annotations


def split_holdout(frame_ids: list[int], every: int) -> tuple[list[int], list[int]]:
    """(train, holdout) positions into `frame_ids`: frames whose index is a multiple of
    `every` are held out; none when every <= 0 or when that would leave fewer than 2
    training frames."""
    if every <= 0:
        return list(range(len(frame_ids))), []
    hold = [k for k, i in enumerate(frame_ids) if i % every == 0]
    held = set(hold)
    train = [k for k in range(len(frame_ids)) if k not in held]
    if len(train) < 2:
        return list(range(len(frame_ids))), []
    return train, hold
