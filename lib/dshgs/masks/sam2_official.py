"""`sam2` mask backend: the official `sam2` package (optional extra `pip install -e '.[sam2]'`,
built with SAM2_BUILD_CUDA=0 on machines without CUDA) and a local checkpoint.

Seed frames (0, then every `reseed_every`): SAM2AutomaticMaskGenerator. Propagation:
SAM2VideoPredictor (init_state over a folder of JPEG frames, add_new_mask per object,
propagate_in_video, logits > 0). A re-seeded mask whose IoU with a tracked one exceeds `merge_iou`
(or that is mostly covered by tracked objects) is dropped; the rest start new ids, and the video
predictor is re-run from that seed frame with every live object. Never downloads anything:
build_sam2(config, checkpoint) with a local checkpoint path.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import cv2
import numpy as np

from ..errors import DshgsError
from .amg import AmgConfig, paint
from .common import MaskResult, check_frames


class Sam2Backend:
    name = "sam2"

    def __init__(self, checkpoint: Path, config: str, reseed_every: int = 20, merge_iou: float = 0.5,
                 device: str = "cpu", **amg):
        try:
            import sam2  # noqa: F401
            from sam2.build_sam import build_sam2, build_sam2_video_predictor
        except ImportError:
            raise DshgsError("01_sam2.backend=sam2: the sam2 package is not installed; "
                             "pip install -e '.[sam2]' (SAM2_BUILD_CUDA=0 without CUDA) or use backend=classical") from None
        checkpoint = Path(checkpoint)
        if not checkpoint.is_file():
            raise DshgsError(f"01_sam2.sam2_checkpoint: {checkpoint} does not exist; give a local SAM2 "
                             "checkpoint (.pt), nothing is downloaded")
        self.cfg = AmgConfig(**amg)
        self.reseed_every, self.merge_iou = int(reseed_every), float(merge_iou)
        try:
            self.image_model = build_sam2(config, str(checkpoint), device=device)
            self.video = build_sam2_video_predictor(config, str(checkpoint), device=device)
        except Exception as e:  # hydra / torch load errors
            raise DshgsError(f"01_sam2.sam2_config/sam2_checkpoint: cannot build SAM2 from {config!r} and "
                             f"{checkpoint} ({str(e).splitlines()[0][:120]})") from None

    def _amg(self, img: np.ndarray) -> list[dict]:
        from sam2.automatic_mask_generator import SAM2AutomaticMaskGenerator

        c = self.cfg
        h, w = img.shape[:2]
        gen = SAM2AutomaticMaskGenerator(
            self.image_model, points_per_side=c.points_per_side, points_per_batch=c.points_per_batch,
            pred_iou_thresh=c.pred_iou_thresh, stability_score_thresh=c.stability_score_thresh,
            stability_score_offset=c.stability_score_offset, box_nms_thresh=c.box_nms_thresh,
            crop_n_layers=c.crop_n_layers, crop_nms_thresh=c.crop_nms_thresh,
            min_mask_region_area=int(c.min_region_area * h * w))
        out = gen.generate(img)
        return sorted(out, key=lambda d: -int(d["area"]))

    def run(self, frames: list[np.ndarray], progress=lambda it, **kw: it, log=None) -> MaskResult:
        import torch

        check_frames(frames)
        T = len(frames)
        h, w = frames[0].shape[:2]
        ids = np.zeros((T, h, w), np.uint32)
        scores: dict[int, float] = {}
        seeds = [0] + (list(range(self.reseed_every, T, self.reseed_every)) if self.reseed_every > 0 else [])
        with tempfile.TemporaryDirectory() as d:
            for t, f in enumerate(frames):  # the video predictor reads a folder of JPEGs
                cv2.imwrite(str(Path(d) / f"{t:05d}.jpg"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, 95])
            objects: dict[int, np.ndarray] = {}  # id -> mask on the current seed frame
            next_id = 1
            for si, s in enumerate(progress(seeds, total=len(seeds), desc="sam2 seeds")):
                end = seeds[si + 1] if si + 1 < len(seeds) else T
                live = {k: ids[s] == k for k in np.unique(ids[s]) if k} if s > 0 else {}
                covered = ids[s] > 0
                for m in self._amg(frames[s]):
                    seg = m["segmentation"].astype(bool)
                    if any((seg & o).sum() / max((seg | o).sum(), 1) > self.merge_iou for o in live.values()):
                        continue
                    if (seg & covered).sum() > 0.5 * seg.sum():
                        continue
                    live[next_id] = seg & ~covered
                    covered |= seg
                    scores[next_id] = float(m["predicted_iou"])
                    next_id += 1
                objects = live
                if not objects:
                    continue
                with torch.inference_mode():
                    state = self.video.init_state(video_path=d)
                    for k, m in objects.items():
                        self.video.add_new_mask(state, frame_idx=s, obj_id=int(k), mask=torch.from_numpy(m))
                    for fi, obj_ids, logits in self.video.propagate_in_video(
                            state, start_frame_idx=s, max_frame_num_to_track=end - s):
                        if fi >= end:
                            break
                        ms = [(logits[j, 0] > 0).cpu().numpy() for j in range(len(obj_ids))]
                        ms = [cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
                              if m.shape != (h, w) else m for m in ms]
                        ids[fi] = paint(ms, [int(o) for o in obj_ids], (h, w))
                    self.video.reset_state(state)
        res = MaskResult.from_ids(ids, backend=self.name, scores=scores)
        res.notes.append(f"sam2: SAM2VideoPredictor propagation, re-seeded every {self.reseed_every} frames")
        return res
