"""`sam2-onnx` mask backend: SAM2's image encoder and prompt/mask decoder on onnxruntime.

Model files (what tools/export_sam2_onnx.py writes; the widely used SAM2 ONNX layout):
  encoder  in  image            float32 [1,3,S,S]   RGB in [0,1] resized to SxS (S=1024),
                                                    normalised with ImageNet mean/std
           out image_embed      float32 [1,256,S/16,S/16]
               high_res_feats_0 float32 [1,32,S/4,S/4]
               high_res_feats_1 float32 [1,64,S/8,S/8]
  decoder  in  image_embed, high_res_feats_0, high_res_feats_1 (as above)
               point_coords     float32 [B,N,2]     (x, y) pixels of the SxS model input
               point_labels     float32 [B,N]       1 fg, 0 bg, 2/3 box corners, -1 padding
               mask_input       float32 [B,1,S/4,S/4]
               has_mask_input   float32 [B] (or [1])
           out masks            float32 [B,M,S/4,S/4] logits (or [B,M,S,S], or image-sized)
               iou_predictions  float32 [B,M]
Without the memory modules, propagation prompts each next frame with a positive point (the most
interior pixel) and the box of the object's mask in the previous frame; new objects are picked up
by re-running automatic mask generation every `reseed_every` frames and merging by IoU.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import DshgsError
from .amg import AmgConfig, generate, mask_box, paint, remove_small
from .common import MaskResult, check_frames

MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)
ENC_IN = "image"
ENC_OUT = ("image_embed", "high_res_feats_0", "high_res_feats_1")
DEC_IN = ENC_OUT + ("point_coords", "point_labels", "mask_input", "has_mask_input")
DEC_OUT = ("masks", "iou_predictions")


def _session(path: Path, what: str):
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise DshgsError(f"01_sam2.onnx_{what}: {path} does not exist; export it with "
                         "tools/export_sam2_onnx.py or set backend=classical")
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    so.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise DshgsError(f"01_sam2.onnx_{what}: cannot load {path} as ONNX ({str(e).splitlines()[0][:120]}); "
                         "re-export it with tools/export_sam2_onnx.py") from None


def _shapes(args) -> dict[str, list]:
    return {a.name: list(a.shape) for a in args}


def _expect(path, what, have: dict, name: str, shape: list) -> None:
    """Static dims of `have[name]` must equal `shape` (None = any)."""
    if name not in have:
        raise DshgsError(f"01_sam2.onnx_{what}: {path} has no tensor {name!r} (has {sorted(have)}); "
                         "it must be a SAM2 export with the names in stages/01_sam2/README.md")
    got = have[name]
    ok = len(got) == len(shape) and all(s is None or not isinstance(g, int) or g == s
                                        for g, s in zip(got, shape))
    if not ok:
        raise DshgsError(f"01_sam2.onnx_{what}: {path} tensor {name!r} has shape {got}, expected {shape}; "
                         "re-export with tools/export_sam2_onnx.py")


class OnnxPredictor:
    """SAM2 image predictor on two onnxruntime sessions (see the module docstring for I/O)."""

    def __init__(self, encoder: Path, decoder: Path):
        self.enc = _session(encoder, "encoder")
        self.dec = _session(decoder, "decoder")
        ei, eo = _shapes(self.enc.get_inputs()), _shapes(self.enc.get_outputs())
        _expect(encoder, "encoder", ei, ENC_IN, [1, 3, None, None])
        S = ei[ENC_IN][2]
        if not isinstance(S, int) or S != ei[ENC_IN][3] or S % 16:
            raise DshgsError(f"01_sam2.onnx_encoder: {encoder} input 'image' must be a fixed square "
                             f"[1,3,S,S] with S divisible by 16 (got {ei[ENC_IN]}); re-export it")
        self.S = S
        feat = {"image_embed": [1, 256, S // 16, S // 16], "high_res_feats_0": [1, 32, S // 4, S // 4],
                "high_res_feats_1": [1, 64, S // 8, S // 8]}
        for n, s in feat.items():
            _expect(encoder, "encoder", eo, n, s)
        di, do = _shapes(self.dec.get_inputs()), _shapes(self.dec.get_outputs())
        for n, s in feat.items():
            _expect(decoder, "decoder", di, n, [None] + s[1:])
        _expect(decoder, "decoder", di, "point_coords", [None, None, 2])
        _expect(decoder, "decoder", di, "point_labels", [None, None])
        _expect(decoder, "decoder", di, "mask_input", [None, 1, S // 4, S // 4])
        _expect(decoder, "decoder", di, "has_mask_input", [None])
        _expect(decoder, "decoder", do, "masks", [None, None, None, None])
        _expect(decoder, "decoder", do, "iou_predictions", [None, None])
        self.has_mask_len1 = di["has_mask_input"][0] == 1
        self.feats = None
        self.size = None

    def set_image(self, img: np.ndarray) -> None:
        """img uint8 RGB [h,w,3]: run the encoder once."""
        h, w = img.shape[:2]
        x = cv2.resize(img, (self.S, self.S), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255.0
        x = ((x - MEAN) / STD).transpose(2, 0, 1)[None]
        out = self.enc.run(list(ENC_OUT), {ENC_IN: np.ascontiguousarray(x, np.float32)})
        self.feats = dict(zip(ENC_OUT, out))
        self.size = (h, w)

    def predict(self, coords: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """coords [B,N,2] pixels (x,y) of the current image, labels [B,N].
        Returns logits [B,M,h,w] float32 at the image size and iou [B,M]."""
        h, w = self.size
        B = coords.shape[0]
        pc = (coords * np.array([self.S / w, self.S / h], np.float32)).astype(np.float32)
        feed = dict(self.feats)
        feed.update(point_coords=pc, point_labels=labels.astype(np.float32),
                    mask_input=np.zeros((B, 1, self.S // 4, self.S // 4), np.float32),
                    has_mask_input=np.zeros(1 if self.has_mask_len1 else B, np.float32))
        masks, iou = self.dec.run(list(DEC_OUT), feed)
        Bm, M = masks.shape[:2]
        if masks.shape[2:] != (h, w):
            flat = masks.reshape(Bm * M, *masks.shape[2:]).transpose(1, 2, 0)
            chunks = [cv2.resize(np.ascontiguousarray(flat[..., i:i + 64]), (w, h),
                                 interpolation=cv2.INTER_LINEAR)
                      for i in range(0, flat.shape[-1], 64)]  # cv2 takes <= 128 channels
            flat = np.concatenate([c.reshape(h, w, -1) for c in chunks], -1)
            masks = flat.transpose(2, 0, 1).reshape(Bm, M, h, w)
        return masks.astype(np.float32), iou.astype(np.float32)


def interior_point(m: np.ndarray) -> np.ndarray:
    """(x, y) pixel-centre coordinates (index + 0.5) of the pixel farthest from the mask edge."""
    d = cv2.distanceTransform(np.pad(m, 1).astype(np.uint8), cv2.DIST_L2, 5)[1:-1, 1:-1]
    y, x = np.unravel_index(int(np.argmax(d)), d.shape)
    return np.array([x + 0.5, y + 0.5], np.float32)


def track_by_prompts(pred, frames: list[np.ndarray], cfg: AmgConfig, reseed_every: int, merge_iou: float,
                     progress=lambda it, **kw: it, min_keep_iou: float = 0.5) -> tuple[np.ndarray, dict]:
    """AMG on frame 0 (and every reseed_every frames), propagation by box+point prompts.

    Returns ids uint32 [T,H,W] and scores {id: mean predicted IoU}."""
    T = len(frames)
    h, w = frames[0].shape[:2]
    min_area = cfg.min_region_area * h * w
    ids = np.zeros((T, h, w), np.uint32)
    alive: dict[int, np.ndarray] = {}
    scores: dict[int, list[float]] = {}
    next_id = 1
    for t in progress(range(T), total=T, desc="sam2-onnx masks"):
        if alive:
            pred.set_image(frames[t])
            keys = list(alive)
            for s in range(0, len(keys), cfg.points_per_batch):
                batch = keys[s:s + cfg.points_per_batch]
                coords, labels = [], []
                for k in batch:
                    b = mask_box(alive[k])
                    coords.append([interior_point(alive[k]), b[:2] + 0.5, b[2:] + 0.5])
                    labels.append([1, 2, 3])
                logits, iou = pred.predict(np.array(coords, np.float32), np.array(labels, np.float32))
                for j, k in enumerate(batch):
                    best = int(np.argmax(iou[j]))
                    m = logits[j, best] > cfg.mask_threshold
                    m = remove_small(remove_small(m, min_area, "holes"), min_area, "islands")
                    if iou[j, best] < min_keep_iou or m.sum() < min_area:
                        del alive[k]  # lost (left the view or occluded): the id ends here
                    else:
                        alive[k] = m
                        scores[k].append(float(iou[j, best]))
        if t == 0 or (reseed_every > 0 and t % reseed_every == 0):
            covered = paint(list(alive.values()), list(alive), (h, w)) > 0
            for c in generate(pred, frames[t], cfg):
                m = c["mask"]
                if alive:
                    inter = [float((m & a).sum()) for a in alive.values()]
                    union = [float((m | a).sum()) for a in alive.values()]
                    if max(i / u for i, u in zip(inter, union)) > merge_iou:
                        continue  # already tracked
                if (m & covered).sum() > 0.5 * m.sum():
                    continue  # mostly a part of tracked objects
                alive[next_id] = m & ~covered
                scores[next_id] = [c["score"]]
                covered |= m
                next_id += 1
        ids[t] = paint(list(alive.values()), list(alive), (h, w))
    return ids, {k: float(np.mean(v)) for k, v in scores.items()}


class Sam2OnnxBackend:
    name = "sam2-onnx"

    def __init__(self, encoder: Path, decoder: Path, reseed_every: int = 20, merge_iou: float = 0.5, **amg):
        known = AmgConfig.__dataclass_fields__
        bad = [k for k in amg if k not in known]
        if bad:
            raise DshgsError(f"sam2-onnx backend: unknown param(s) {bad}; known: {sorted(known)}")
        self.cfg = AmgConfig(**amg)
        self.reseed_every, self.merge_iou = int(reseed_every), float(merge_iou)
        self.pred = OnnxPredictor(encoder, decoder)

    def run(self, frames: list[np.ndarray], progress=lambda it, **kw: it, log=None) -> MaskResult:
        check_frames(frames)
        ids, scores = track_by_prompts(self.pred, frames, self.cfg, self.reseed_every, self.merge_iou,
                                       progress)
        res = MaskResult.from_ids(ids, backend=self.name, scores=scores)
        res.notes.append("sam2-onnx: propagated without memory modules (each frame prompted with the "
                         f"previous mask's box and interior point), re-seeded every {self.reseed_every} frames")
        return res
