"""Automatic mask generation around a promptable decoder (our numpy version of SAM's
`SamAutomaticMaskGenerator`): point grid per crop, batches of `points_per_batch`, predicted-IoU
and stability-score filters, masks touching a crop edge dropped, box NMS within and across crops,
small-region / hole cleanup.

The model side is a `Predictor`: `set_image(img)` then `predict(coords [B,N,2] float32 pixels of
that image, labels [B,N] float32) -> (logits [B,M,h,w] float32 at the image size, iou [B,M])`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np


class Predictor(Protocol):
    def set_image(self, img: np.ndarray) -> None: ...
    def predict(self, coords: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass
class AmgConfig:
    points_per_side: int = 16
    points_per_batch: int = 128
    crop_n_layers: int = 1
    crop_overlap_ratio: float = 512 / 1500
    pred_iou_thresh: float = 0.8
    stability_score_thresh: float = 0.95
    stability_score_offset: float = 1.0
    mask_threshold: float = 0.0
    box_nms_thresh: float = 0.7
    crop_nms_thresh: float = 0.7
    min_region_area: float = 0.004  # fraction of the frame, for small-region and hole cleanup


def point_grid(n: int) -> np.ndarray:
    """[n*n,2] points (x, y) in [0,1]: cell centres of an n x n grid."""
    off = 1 / (2 * n)
    s = np.linspace(off, 1 - off, n)
    xs, ys = np.meshgrid(s, s)
    return np.stack([xs.ravel(), ys.ravel()], 1)


def crop_boxes(w: int, h: int, n_layers: int, overlap_ratio: float) -> list[tuple[list[int], int]]:
    """[(x0,y0,x1,y1), layer]: the full image, then 2^i x 2^i overlapping crops per layer i."""
    out = [([0, 0, w, h], 0)]
    short = min(w, h)
    for i in range(1, n_layers + 1):
        k = 2 ** i
        ov = int(overlap_ratio * short * (2 / k))
        cw = int(np.ceil((ov * (k - 1) + w) / k))
        ch = int(np.ceil((ov * (k - 1) + h) / k))
        for yi in range(k):
            for xi in range(k):
                x0, y0 = int((cw - ov) * xi), int((ch - ov) * yi)
                out.append(([x0, y0, min(x0 + cw, w), min(y0 + ch, h)], i))
    return out


def stability_score(logits: np.ndarray, thr: float, offset: float) -> np.ndarray:
    """IoU of (logits > thr+offset) with (logits > thr-offset), per mask. logits [..., h, w]."""
    inter = (logits > thr + offset).sum((-1, -2)).astype(np.float64)
    union = (logits > thr - offset).sum((-1, -2)).astype(np.float64)
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def mask_box(m: np.ndarray) -> np.ndarray:
    """XYXY box [4] (x1,y1 inclusive) of a bool mask; zeros when empty."""
    ys = np.nonzero(m.any(1))[0]
    xs = np.nonzero(m.any(0))[0]
    if len(xs) == 0:
        return np.zeros(4)
    return np.array([xs[0], ys[0], xs[-1], ys[-1]], np.float64)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of XYXY boxes (inclusive pixel extents) a [n,4], b [m,4] -> [n,m]."""
    ax0, ay0, ax1, ay1 = [a[:, i:i + 1] for i in range(4)]
    bx0, by0, bx1, by1 = [b[:, i][None] for i in range(4)]
    iw = np.clip(np.minimum(ax1, bx1) - np.maximum(ax0, bx0) + 1, 0, None)
    ih = np.clip(np.minimum(ay1, by1) - np.maximum(ay0, by0) + 1, 0, None)
    inter = iw * ih
    aa = (ax1 - ax0 + 1) * (ay1 - ay0 + 1)
    ab = (bx1 - bx0 + 1) * (by1 - by0 + 1)
    return inter / np.maximum(aa + ab - inter, 1e-9)


def nms(boxes: np.ndarray, scores: np.ndarray, thr: float) -> np.ndarray:
    """Indices kept by greedy box NMS, highest score first (ties: lower index first)."""
    order = np.argsort(-scores, kind="stable")
    keep = []
    iou = box_iou(boxes, boxes) if len(boxes) else np.zeros((0, 0))
    suppressed = np.zeros(len(boxes), bool)
    for i in order:
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= iou[i] > thr
    return np.array(keep, np.int64)


def remove_small(m: np.ndarray, area: float, mode: str) -> np.ndarray:
    """mode "holes": fill holes smaller than area; "islands": drop components smaller than area."""
    holes = mode == "holes"
    work = (~m if holes else m).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(work, connectivity=8)
    small = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] < area]
    if not small:
        return m
    fix = np.isin(lab, small)
    return m | fix if holes else m & ~fix


def _touches_crop_edge(box: np.ndarray, crop: list[int], w: int, h: int, tol: float = 2.0) -> bool:
    """A mask box on a crop edge that is not an image edge (the object is cut by the crop)."""
    x0, y0, x1, y1 = crop
    b = box + np.array([x0, y0, x0, y0])
    near_crop = np.abs(b - np.array([x0, y0, x1 - 1, y1 - 1])) <= tol
    near_img = np.abs(b - np.array([0, 0, w - 1, h - 1])) <= tol
    return bool((near_crop & ~near_img).any())


def generate(pred: Predictor, img: np.ndarray, cfg: AmgConfig) -> list[dict]:
    """All masks of uint8 RGB img [H,W,3]: [{"mask": bool [H,W], "score", "box" [4], "crop_layer"}],
    sorted by area, largest first."""
    h, w = img.shape[:2]
    min_area = cfg.min_region_area * h * w
    cand = []
    for crop, layer in crop_boxes(w, h, cfg.crop_n_layers, cfg.crop_overlap_ratio):
        x0, y0, x1, y1 = crop
        sub = img[y0:y1, x0:x1]
        cw, ch = x1 - x0, y1 - y0
        pred.set_image(sub)
        pts = point_grid(cfg.points_per_side) * np.array([cw, ch])
        crop_c = []
        for s in range(0, len(pts), cfg.points_per_batch):
            p = pts[s:s + cfg.points_per_batch].astype(np.float32)
            logits, iou = pred.predict(p[:, None, :], np.ones((len(p), 1), np.float32))
            B, M = iou.shape
            logits = logits.reshape(B * M, *logits.shape[2:])
            iou = iou.reshape(-1)
            keep = iou > cfg.pred_iou_thresh
            stab = stability_score(logits, cfg.mask_threshold, cfg.stability_score_offset)
            keep &= stab >= cfg.stability_score_thresh
            for k in np.nonzero(keep)[0]:
                m = logits[k] > cfg.mask_threshold
                if not m.any():
                    continue
                box = mask_box(m)
                if _touches_crop_edge(box, crop, w, h):
                    continue
                crop_c.append({"m": m, "score": float(iou[k]), "box": box})
        if not crop_c:
            continue
        kept = nms(np.stack([c["box"] for c in crop_c]), np.array([c["score"] for c in crop_c]),
                   cfg.box_nms_thresh)
        for k in kept:
            c = crop_c[k]
            full = np.zeros((h, w), bool)
            full[y0:y1, x0:x1] = c["m"]
            cand.append({"mask": full, "score": c["score"], "box": c["box"] + [x0, y0, x0, y0],
                         "crop_layer": layer, "crop_area": float(cw * ch)})
    if not cand:
        return []
    if cfg.crop_n_layers > 0:  # across crops: prefer masks from smaller crops (finer view), like SAM
        kept = nms(np.stack([c["box"] for c in cand]), np.array([1.0 / c["crop_area"] for c in cand]),
                   cfg.crop_nms_thresh)
        cand = [cand[k] for k in kept]
    # small-region cleanup, then NMS again with a bonus for untouched masks (as in SAM)
    out = []
    for c in cand:
        m = remove_small(c["mask"], min_area, "holes")
        changed = m is not c["mask"]
        m2 = remove_small(m, min_area, "islands")
        changed |= m2 is not m
        if m2.sum() < min_area:
            continue
        out.append({"mask": m2, "score": c["score"], "box": mask_box(m2), "crop_layer": c["crop_layer"],
                    "_nms": 0.0 if changed else 1.0})
    if not out:
        return []
    kept = nms(np.stack([o["box"] for o in out]), np.array([o["_nms"] for o in out]), cfg.box_nms_thresh)
    out = [out[k] for k in sorted(kept)]
    for o in out:
        del o["_nms"]
    out.sort(key=lambda o: -int(o["mask"].sum()))
    return out


def paint(masks: list[np.ndarray], ids: list[int], shape: tuple[int, int]) -> np.ndarray:
    """uint32 id map [H,W]: larger masks first so that smaller ones (parts, objects in front) stay."""
    out = np.zeros(shape, np.uint32)
    order = np.argsort([-int(m.sum()) for m in masks], kind="stable")
    for k in order:
        out[masks[k]] = ids[k]
    return out
