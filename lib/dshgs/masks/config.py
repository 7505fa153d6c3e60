"""Stage 01's params, typed (defaults, one-line docs, ranges). Imports nothing heavy: the
stage module loads it for every CLI command."""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import DshgsError
from ..params import param


@dataclass
class MasksConfig:
    backend: str = param("auto", "`auto`: SAM2 when its package and checkpoint are there, else SAM2-ONNX when "
                         "both ONNX files are set, else ISNet when its model is installed and `auto_isnet` is on, "
                         "else classical (no weights)",
                         choices=("auto", "sam2", "sam2-onnx", "isnet", "classical"))
    points_per_side: int = param(16, "automatic mask generation (sam2, sam2-onnx): prompt grid side; the paper "
                                 "uses 64", lo=1)
    points_per_batch: int = param(128, "prompts per decoder batch", lo=1)
    crop_n_layers: int = param(1, "extra crop layers of the automatic mask generator", lo=0)
    pred_iou_thresh: float = param(0.8, "keep masks whose predicted IoU is at least this", lo=0, hi=1)
    stability_score_thresh: float = param(0.95, "keep masks at least this stable under threshold shifts", lo=0, hi=1)
    stability_score_offset: float = param(1.0, "logit offset of the stability score", lo=0)
    box_nms_thresh: float = param(0.7, "box IoU above which the lower-scored mask is dropped", lo=0, hi=1)
    min_region_area: float = param(0.004, "fraction of the frame; smaller regions and holes are cleaned up",
                                   lo=0, hi=1)
    reseed_every: int = param(20, "frames between automatic re-seeding (new objects); 0 = first frame only", lo=0)
    merge_iou: float = param(0.5, "a re-seeded mask with IoU above this with a tracked one keeps its id",
                             lo=0, hi=1)
    sam2_checkpoint: str = param("", "local SAM2 checkpoint (.pt); empty = not configured (never downloaded)")
    sam2_config: str = param("", "its config name, e.g. configs/sam2.1/sam2.1_hiera_t.yaml")
    onnx_encoder: str = param("", "exported SAM2 image encoder (tools/export_sam2_onnx.py)")
    onnx_decoder: str = param("", "exported SAM2 prompt decoder")
    isnet_model: str = param("", "ISNet ONNX file; empty = the one `make setup` installs, sha256 checked "
                             "($DSHGS_MODELS or ~/.cache/dshgs/models/isnet-small.onnx)")
    auto_isnet: bool = param(False, "`auto` takes ISNet when its model is installed. Off until the motion "
                             "verdict gains from whole objects: today they add little to the final masks and "
                             "cost the synth courtyard (bench/results/motion.md)")
    isnet_size: int = param(768, "side of ISNet's square input, a multiple of 64 (trained at 1024; on DAVIS "
                            "at 480 px 768 scores above 640 and 1024: bench/results/masks.md)", lo=64, hi=2048)
    isnet_every: int = param(2, "run ISNet on 1 frame in this many; the frames between carry the previous "
                             "objects along the optical flow (2: within 2 s a frame on 2 busy cores)", lo=1)
    isnet_threshold: float = param(0.5, "foreground probability above which a pixel is salient", lo=0, hi=1,
                                   lo_open=True, hi_open=True)
    classical_region_size: int = param(14, "classical: SLIC superpixel side (px at the working resolution)", lo=2)
    classical_target_regions: int = param(24, "classical: stop merging when this many regions remain", lo=1)
    classical_max_cost: float = param(14.0, "classical: ... or when the cheapest merge costs more than this", lo=0)
    classical_edge_weight: float = param(60.0, "classical: weight of the mean boundary gradient (gradient in [0,1] units)", lo=0)
    classical_temporal_weight: float = param(8.0, "classical: extra cost to merge superpixels that had different ids", lo=0)

    @staticmethod
    def check_rules(p: dict) -> None:
        """The rules the ranges cannot say (`p`: every param, defaults filled in)."""
        if int(p["isnet_size"]) % 64:
            raise DshgsError(f"01_sam2 param isnet_size={p['isnet_size']} is not a multiple of 64 (ISNet pools "
                             "six times by 2); use e.g. 640 (--set sam2.isnet_size=640)")
