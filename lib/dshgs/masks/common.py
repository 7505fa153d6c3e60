"""Shared pieces of the mask backends: the result type, input checks, frame loading."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import DshgsError


@dataclass
class MaskResult:
    """ids: uint32 [T,H,W] instance id per pixel, 0 = no instance.
    instances: [{"id", "first", "last", "area": {frame(str): px}, "score", "source"}] sorted by id;
    "source" is the cue that formed the instance (the backend's name unless `sources` says)."""

    ids: np.ndarray
    backend: str
    instances: list[dict] = field(default_factory=list)
    config: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @classmethod
    def from_ids(cls, ids: np.ndarray, backend: str, scores: dict[int, float] | None = None,
                 config: dict | None = None, sources: dict[int, str] | None = None) -> "MaskResult":
        ids = np.ascontiguousarray(ids, dtype=np.uint32)
        per: dict[int, dict] = {}
        for t in range(ids.shape[0]):
            u, c = np.unique(ids[t], return_counts=True)
            for i, a in zip(u.tolist(), c.tolist()):
                if i == 0:
                    continue
                d = per.setdefault(i, {"id": i, "first": t, "last": t, "area": {}})
                d["last"] = t
                d["area"][str(t)] = int(a)
        inst = []
        for i in sorted(per):
            d = per[i]
            d["score"] = float(scores.get(i, 1.0)) if scores else 1.0
            d["source"] = (sources or {}).get(i, backend)
            inst.append(d)
        return cls(ids=ids, backend=backend, instances=inst, config=config or {})


def check_frames(frames: list[np.ndarray]) -> None:
    """Raise DshgsError unless frames is >= 2 uint8 RGB images of one size."""
    if len(frames) == 0:
        raise DshgsError("01_sam2: the source has no frames; re-run ingest (source/frames/*.png is empty)")
    if len(frames) < 2:
        raise DshgsError("01_sam2: only 1 frame in source/frames; masks are tracked through a video, "
                         "give at least 2 frames (check source.start/end/stride)")
    h, w = frames[0].shape[:2]
    for t, f in enumerate(frames):
        if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
            raise DshgsError(f"01_sam2: frame {t} is not uint8 RGB [H,W,3] (got {f.dtype} {f.shape}); "
                             "re-ingest the source")
        if f.shape[:2] != (h, w):
            raise DshgsError(f"01_sam2: frame {t} is {f.shape[1]}x{f.shape[0]} but frame 0 is {w}x{h}; "
                             "all frames must have one size (re-ingest with source.max_side)")


def load_frames(paths: list[Path], max_side: int = 0) -> list[np.ndarray]:
    """Read RGB uint8 frames; when max_side > 0, shrink so the longer side is <= max_side."""
    out = []
    for p in paths:
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DshgsError(f"01_sam2: cannot read frame {p}; re-run ingest")
        img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if max_side and max(img.shape[:2]) > max_side:
            s = max_side / max(img.shape[:2])
            img = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)),
                             interpolation=cv2.INTER_AREA)
        out.append(img)
    return out


def id_colors(n: int, seed: int = 0) -> np.ndarray:
    """uint8 [n,3] colours, index 0 black."""
    rng = np.random.default_rng(seed)
    c = rng.integers(40, 256, size=(max(n, 1), 3), dtype=np.uint8)
    c[0] = 0
    return c


def contact_sheet(frames: list[np.ndarray], ids: np.ndarray, k: int = 4) -> np.ndarray:
    """uint8 RGB image: k evenly spaced frames (top) with their coloured id maps (bottom)."""
    T = len(frames)
    sel = np.unique(np.linspace(0, T - 1, min(k, T)).round().astype(int))
    col = id_colors(int(ids.max()) + 1)
    top = np.concatenate([frames[t] for t in sel], 1)
    bot = []
    for t in sel:
        c = col[ids[t]]
        over = (0.45 * frames[t] + 0.55 * c).astype(np.uint8)
        edge = np.zeros(ids[t].shape, bool)
        edge[:, 1:] |= ids[t][:, 1:] != ids[t][:, :-1]
        edge[1:, :] |= ids[t][1:, :] != ids[t][:-1, :]
        over[edge] = 255
        bot.append(over)
    return np.concatenate([top, np.concatenate(bot, 1)], 0)
