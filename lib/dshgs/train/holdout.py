"""The hold-out rule both trainers use: one frame in every `every` is kept for evaluation
and never trained on, like mip-NeRF 360 / 3DGS's `llffhold`, but offset to the middle of
each block (index % every == every // 2) and never the clip's first or last frame.

Why not llffhold's multiples of `every`: that holds out frame 0, the end of the camera's
path. A video's end frames see content that few other frames see, so holding one out
measures extrapolation, not novel-view quality, and it leaves a frame of the delivered
render (static layer, background video) that no step ever trained. On DAVIS it was the
worst rendered frame of camel, car-roundabout and horsejump-high (car-roundabout frame 0:
static pixels 24.7 dB against 29.4 dB over the clip). A held-out frame between two trained
neighbours is the interpolation view a held-out metric is meant to measure.
"""
from __future__ import annotations


def holdout_positions(frame_ids: list[int], every: int) -> list[int]:
    """Positions into `frame_ids` of the frames held out: index % every == every // 2,
    neither the first nor the last position (so every held-out frame lies between two
    frames that may be trained)."""
    if every <= 0:
        return []
    last = len(frame_ids) - 1
    return [k for k, i in enumerate(frame_ids) if i % every == every // 2 and 0 < k < last]


def split_holdout(frame_ids: list[int], every: int) -> tuple[list[int], list[int]]:
    """(train, holdout) positions into `frame_ids` by `holdout_positions`; none held out
    when every <= 0 or when that would leave fewer than 2 training frames."""
    hold = holdout_positions(frame_ids, every)
    held = set(hold)
    train = [k for k in range(len(frame_ids)) if k not in held]
    if len(train) < 2:
        return list(range(len(frame_ids))), []
    return train, hold
