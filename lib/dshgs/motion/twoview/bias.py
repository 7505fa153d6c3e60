"""The semantic bias set of Eq. 1: regions that are sparse in matches without moving
(sky, road, other low-texture stuff), so that they are never called dynamic.

Two backends, same face `bias(image_rgb_uint8 [H,W,3]) -> bool [H,W]`:
  LowTextureBias  weights-free stand-in: low-gradient regions that touch the top or bottom
                  border of the image (where sky and road are). Good at: flat sky, smooth
                  asphalt, walls. Bad at: textured sky (clouds) or road (markings); it also
                  hits a textureless object that fills the bottom of the frame.
  OnnxSemanticBias an ONNX semantic segmentation model run with onnxruntime; the pixels whose
                  arg-max class is in `labels` are the bias set. Good at: real sky/road.
                  Bad at: whatever its training set lacks; needs a model file.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from ...errors import DshgsError


class LowTextureBias:
    """Low-gradient regions touching the top or bottom border.

    grad_thr:  mean Sobel gradient magnitude (intensity in [0,1] per pixel) over a
               `window` x `window` box under which a pixel counts as textureless.
    min_frac:  a region must cover at least this fraction of the image.
    max_cover: a frame whose low-texture regions cover more than this fraction of it says
               nothing (empty bias): it is blurred (a fast camera) or dark, and then objects
               are as textureless as sky or road.
    """

    def __init__(self, grad_thr: float = 0.02, window: int = 15, min_frac: float = 0.02,
                 max_cover: float = 0.6):
        self.grad_thr, self.window, self.min_frac = grad_thr, window, min_frac
        self.max_cover = max_cover

    def __call__(self, image: np.ndarray) -> np.ndarray:
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
        gray = cv2.GaussianBlur(gray, (0, 0), 1.0)
        gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        mag = cv2.boxFilter(np.sqrt(gx * gx + gy * gy), -1, (self.window, self.window))
        low = (mag < self.grad_thr).astype(np.uint8)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(low, connectivity=4)
        h, w = low.shape
        border = set(np.unique(lab[0])) | set(np.unique(lab[-1]))
        keep = np.zeros(n, bool)
        for k in border:
            if k != 0 and stats[k, cv2.CC_STAT_AREA] >= self.min_frac * h * w:
                keep[k] = True
        out = keep[lab]
        if out.mean() > self.max_cover:
            return np.zeros_like(out)
        return out


class OnnxSemanticBias:
    """Semantic segmentation with an ONNX model: input float32 [1,3,h,w] RGB in [0,1] (then
    (x - mean) / std), output scores [1,C,h',w']; bias = arg-max class in `labels`.

    labels: class indices (int) or names; names are looked up in the model's metadata
            property "labels" (a JSON list of class names, index = class id).
    size:   (w, h) the image is resized to when the model's input has no fixed size.
    """

    def __init__(self, model_path: str | Path, labels: list, size: tuple[int, int] = (512, 288),
                 mean: tuple = (0.0, 0.0, 0.0), std: tuple = (1.0, 1.0, 1.0)):
        import onnxruntime as ort

        path = Path(model_path)
        if not path.is_file():
            raise DshgsError(f"03_classify bias_model {path}: file not found; give an ONNX "
                             "semantic segmentation model or set bias=lowtex")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 2
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        shp = inp.shape
        fixed = len(shp) == 4 and isinstance(shp[2], int) and isinstance(shp[3], int)
        self.size = (shp[3], shp[2]) if fixed else tuple(size)
        self.mean = np.asarray(mean, np.float32).reshape(1, 3, 1, 1)
        self.std = np.asarray(std, np.float32).reshape(1, 3, 1, 1)
        self.label_ids = self._resolve(labels)

    def _resolve(self, labels: list) -> np.ndarray:
        names = None
        meta = self.session.get_modelmeta().custom_metadata_map
        if "labels" in meta:
            names = json.loads(meta["labels"])
        ids = []
        for lab in labels:
            if isinstance(lab, int) or (isinstance(lab, str) and lab.isdigit()):
                ids.append(int(lab))
            elif names is not None and lab in names:
                ids.append(names.index(lab))
            else:
                raise DshgsError(f"03_classify bias_labels: label {lab!r} is not in the model's "
                                 f"metadata 'labels' ({names}); give class indices instead")
        return np.asarray(ids, np.int64)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        h, w = image.shape[:2]
        x = cv2.resize(image, self.size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        x = (x.transpose(2, 0, 1)[None] - self.mean) / self.std
        scores = self.session.run(None, {self.input_name: x.astype(np.float32)})[0]
        cls = np.argmax(scores[0], axis=0).astype(np.int32)
        hit = np.isin(cls, self.label_ids).astype(np.uint8)
        return cv2.resize(hit, (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)


def make_bias(kind: str, model_path: str = "", labels: list | None = None, **kw):
    """`kind`: "lowtex" (weights-free), "onnx" (needs model_path), "none" (returns None)."""
    if kind == "none":
        return None
    if kind == "lowtex":
        return LowTextureBias(**kw)
    if kind == "onnx":
        return OnnxSemanticBias(model_path, labels or ["sky", "road"])
    raise DshgsError(f"03_classify param bias={kind!r}: use lowtex, onnx or none")


def bias_fraction(bias_mask: np.ndarray, id_map: np.ndarray, n_ids: int) -> np.ndarray:
    """[K] fraction of each instance's pixels inside the bias set (resizing the bias mask to
    the id map's resolution); 0 for ids absent from the frame."""
    ids, frac = bias_fraction_present(bias_mask, id_map)
    out = np.zeros(n_ids)
    keep = ids < n_ids
    out[ids[keep]] = frac[keep]
    return out


def bias_fraction_present(bias_mask: np.ndarray, id_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ids [m] present in the frame, sorted; fraction of each one's pixels in the bias set
    [m]): bias_fraction over only the ids present, O(pixels) whatever the id range."""
    if bias_mask.shape != id_map.shape:
        bias_mask = cv2.resize(bias_mask.astype(np.uint8), id_map.shape[::-1],
                               interpolation=cv2.INTER_NEAREST).astype(bool)
    ids = id_map.ravel().astype(np.int64)
    present, inverse, area = np.unique(ids, return_inverse=True, return_counts=True)
    hit = np.bincount(inverse[bias_mask.ravel()], minlength=len(present)).astype(np.float64)
    return present, hit / area.astype(np.float64)
