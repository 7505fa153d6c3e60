"""`classical` mask backend: object-sized regions from an over-segmentation, tracked by overlap.

No weights. Per frame:
  1. SLIC superpixels (opencv-contrib ximgproc) on the CIE-Lab image.
  2. Agglomerative merging over the superpixel adjacency graph: the cheapest pair merges first,
     cost = Lab colour distance of the two means + `edge_weight` x mean gradient along the shared
     boundary + `temporal_weight` when the pair carried different ids in the previous frame
     (after warping it with the background motion). Tiny regions are merged first (half cost)
     so nothing below `min_region_area` survives. Merging stops at `max_cost` or when
     `target_regions` remain.
  3. Ids: the previous id map is pulled into this frame along the dense flow (DIS) from this
     frame to the previous one, so moving objects carry their id to where they went (the
     background homography from ORB + RANSAC is used when the flow is off); a region takes the previous id that covers most of it when
     that covers > `match_frac` of its area, else a new id.

Why the temporal term: merging the same superpixels in the same way every frame keeps regions (and
so ids) stable; a region that is really two differently coloured things still splits, because
colour and edge costs are unchanged by it.
"""
from __future__ import annotations

import heapq
from math import sqrt
from dataclasses import dataclass, asdict

import cv2
import numpy as np

from ..errors import DshgsError
from .common import MaskResult, check_frames


@dataclass
class ClassicalConfig:
    region_size: int = 14         # SLIC superpixel side, px (at the working resolution)
    ruler: float = 12.0           # SLIC compactness
    target_regions: int = 24      # stop merging when this many regions remain
    max_cost: float = 14.0        # ... or when the cheapest merge costs more than this
    edge_weight: float = 60.0     # weight of the mean boundary gradient (gradient in [0,1] units)
    temporal_weight: float = 8.0  # extra cost to merge superpixels that had different ids
    min_region_area: float = 0.004  # fraction of the frame; smaller regions are merged away
    match_frac: float = 0.5       # fraction of a region the previous id must cover to be kept
    join_colour: float = 12.0     # Lab distance under which a second region may share a carried id
    orb_features: int = 1000
    track_by_flow: bool = True    # carry ids along the dense flow (else along the homography)
    motion_weight: float = 3.0    # cost per px of difference in motion relative to the background


def _lab(img: np.ndarray) -> np.ndarray:
    """uint8 RGB [H,W,3] -> float32 Lab [H,W,3] with L in [0,100]."""
    return cv2.cvtColor(img.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)


def _gradient(lab: np.ndarray) -> np.ndarray:
    """Colour gradient magnitude [H,W] float32, roughly in [0,1] (Lab channel units / 100)."""
    g = np.zeros(lab.shape[:2], np.float32)
    for c in range(3):
        gx = cv2.Sobel(lab[..., c], cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(lab[..., c], cv2.CV_32F, 0, 1, ksize=3)
        g += gx * gx + gy * gy
    return np.sqrt(g) / 800.0


def superpixels(lab: np.ndarray, cfg: ClassicalConfig) -> np.ndarray:
    """SLIC labels [H,W] int32 in 0..n-1."""
    slic = cv2.ximgproc.createSuperpixelSLIC(lab, algorithm=cv2.ximgproc.SLICO,
                                             region_size=cfg.region_size, ruler=cfg.ruler)
    slic.iterate(5)
    slic.enforceLabelConnectivity(max(4, cfg.region_size ** 2 // 4))
    lab_ids = slic.getLabels().astype(np.int64)
    _, inv = np.unique(lab_ids, return_inverse=True)
    return inv.reshape(lab_ids.shape).astype(np.int32)


def _adjacency(sp: np.ndarray, grad: np.ndarray, n: int):
    """Pairs (a<b) of touching superpixels with boundary length and summed boundary gradient."""
    a = np.concatenate([sp[:, :-1].ravel(), sp[:-1, :].ravel()])
    b = np.concatenate([sp[:, 1:].ravel(), sp[1:, :].ravel()])
    g = np.concatenate([np.maximum(grad[:, :-1], grad[:, 1:]).ravel(),
                        np.maximum(grad[:-1, :], grad[1:, :]).ravel()])
    m = a != b
    a, b, g = a[m], b[m], g[m]
    lo, hi = np.minimum(a, b).astype(np.int64), np.maximum(a, b).astype(np.int64)
    key = lo * n + hi
    uk, inv = np.unique(key, return_inverse=True)
    length = np.bincount(inv).astype(np.float64)
    gsum = np.bincount(inv, weights=g)
    return uk // n, uk % n, length, gsum


def motion_residual(flow: np.ndarray, H: np.ndarray | None) -> np.ndarray:
    """[H,W,2] float32: dense flow [H,W,2] (this frame -> another, px) minus the flow the background
    homography H (same direction) predicts; ~0 on the static background, the object's own motion on
    a moving object. Zero when H is None (no reliable background motion)."""
    h, w = flow.shape[:2]
    if H is None:
        return np.zeros((h, w, 2), np.float32)
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    pts = np.stack([xs, ys], -1).reshape(-1, 1, 2)
    bg = cv2.perspectiveTransform(pts, H).reshape(h, w, 2) - pts.reshape(h, w, 2)
    return (flow - bg).astype(np.float32)


def merge_regions(lab: np.ndarray, sp: np.ndarray, prior: np.ndarray | None,
                  cfg: ClassicalConfig, motion: np.ndarray | None = None) -> np.ndarray:
    """Group superpixels into regions. prior: int [n] previous id per superpixel (0 = none);
    motion: [H,W,2] motion relative to the background (px) or None.

    Returns region labels [H,W] int32 in 0..R-1."""
    n = int(sp.max()) + 1
    h, w = sp.shape
    flat = sp.ravel()
    cnt = np.bincount(flat, minlength=n).astype(np.float64)
    sums = np.stack([np.bincount(flat, weights=lab[..., c].ravel(), minlength=n) for c in range(3)], 1)
    if motion is not None and cfg.motion_weight > 0:
        msum = np.stack([np.bincount(flat, weights=motion[..., c].ravel(), minlength=n) for c in range(2)], 1)
    else:
        msum = np.zeros((n, 2))
    grad = _gradient(lab)
    ea, eb, elen, egrad = _adjacency(sp, grad, n)
    min_area = cfg.min_region_area * h * w

    parent = list(range(n))
    adj: list[dict[int, list[float]]] = [dict() for _ in range(n)]
    for a, b, ln, gs in zip(ea.tolist(), eb.tolist(), elen.tolist(), egrad.tolist()):
        adj[a][b] = [ln, gs]
        adj[b][a] = [ln, gs]
    pid = prior.copy() if prior is not None else np.zeros(n, np.int64)
    version = [0] * n

    # plain Python lists: the merge loop is scalar code, numpy indexing would dominate it
    S = sums.tolist()
    Mo = msum.tolist()
    C = cnt.tolist()
    P = pid.tolist()
    ew, tw, mw = cfg.edge_weight, cfg.temporal_weight, cfg.motion_weight

    def cost(a: int, b: int) -> float:
        ln, gs = adj[a][b]
        ca, cb = C[a], C[b]
        sa, sb, ma, mb = S[a], S[b], Mo[a], Mo[b]
        d = sqrt((sa[0] / ca - sb[0] / cb) ** 2 + (sa[1] / ca - sb[1] / cb) ** 2 + (sa[2] / ca - sb[2] / cb) ** 2)
        c = d + ew * gs / ln + mw * sqrt((ma[0] / ca - mb[0] / cb) ** 2 + (ma[1] / ca - mb[1] / cb) ** 2)
        if P[a] != P[b] and P[a] > 0 and P[b] > 0:
            c += tw
        if min(ca, cb) < min_area:
            c = 0.5 * c - 1e3  # tiny regions always merge, into their cheapest neighbour first
        return c

    heap = [(cost(a, b), a, b, 0, 0) for a, b in zip(ea.tolist(), eb.tolist())]
    heapq.heapify(heap)
    alive = n
    while heap and alive > cfg.target_regions:
        c, a, b, va, vb = heapq.heappop(heap)
        if parent[a] != a or parent[b] != b or version[a] != va or version[b] != vb:
            continue
        if c > cfg.max_cost:
            break
        # merge b into a (keep the larger as representative: fewer dict moves)
        if C[b] > C[a]:
            a, b = b, a
        parent[b] = a
        C[a] += C[b]
        S[a] = [x + y for x, y in zip(S[a], S[b])]
        Mo[a] = [x + y for x, y in zip(Mo[a], Mo[b])]
        if P[a] != P[b]:  # keep the larger part's previous id (cheap approximation of the majority)
            P[a] = P[a] if P[a] > 0 else P[b]
        for nb, (ln, gs) in adj[b].items():
            if nb == a:
                continue
            del adj[nb][b]
            if nb in adj[a]:
                adj[a][nb][0] += ln
                adj[a][nb][1] += gs
            else:
                adj[a][nb] = [ln, gs]
            adj[nb][a] = adj[a][nb]
        del adj[a][b]
        adj[b] = {}
        alive -= 1
        version[a] += 1
        for nb in adj[a]:
            heapq.heappush(heap, (cost(a, nb), a, nb, version[a], version[nb]))
    # resolve roots
    root = np.array(parent)
    while True:
        nxt = root[root]
        if np.array_equal(nxt, root):
            break
        root = nxt
    _, compact = np.unique(root, return_inverse=True)
    return compact[sp].astype(np.int32)


def background_homography(f1: tuple, f2: tuple) -> np.ndarray | None:
    """3x3 homography mapping image-1 pixels to image-2 pixels from ORB (keypoints, descriptors)
    of each, or None when matching fails."""
    (k1, d1), (k2, d2) = f1, f2
    if d1 is None or d2 is None or len(k1) < 8 or len(k2) < 8:
        return None
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d1, d2)
    if len(matches) < 12:
        return None
    p1 = np.float32([k1[m.queryIdx].pt for m in matches])
    p2 = np.float32([k2[m.trainIdx].pt for m in matches])
    H, inl = cv2.findHomography(p1, p2, cv2.RANSAC, 3.0)
    if H is None or inl.sum() < 10:
        return None
    return H


def pull_ids(ids: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """ids of the previous frame at the pixels this frame's flow (this -> previous) points to."""
    h, w = ids.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(ids.astype(np.float32), xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_NEAREST,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.int64)


def _warp_ids(ids: np.ndarray, H: np.ndarray | None) -> np.ndarray:
    if H is None:
        return ids
    h, w = ids.shape
    return cv2.warpPerspective(ids.astype(np.float32), H, (w, h), flags=cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.int64)


def _majority(labels: np.ndarray, values: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per label 0..n-1: the most frequent non-zero value and the fraction of the label it covers."""
    lab = labels.ravel().astype(np.int64)
    val = values.ravel().astype(np.int64)
    area = np.bincount(lab, minlength=n).astype(np.float64)
    m = val > 0
    if not m.any():
        return np.zeros(n, np.int64), np.zeros(n)
    uv, vinv = np.unique(val[m], return_inverse=True)
    key = lab[m] * len(uv) + vinv
    uk, c = np.unique(key, return_counts=True)
    best = np.zeros(n, np.int64)
    bestc = np.zeros(n)
    order = np.argsort(c, kind="stable")  # ascending: the last write per label is its max
    ul = uk[order] // len(uv)
    best[ul] = uv[uk[order] % len(uv)]
    bestc[ul] = c[order]
    return best, bestc / np.maximum(area, 1)


class ClassicalBackend:
    """Tracked over-segmentation. `run(frames)` -> MaskResult (see common.py)."""

    name = "classical"

    def __init__(self, **conf):
        known = ClassicalConfig.__dataclass_fields__
        bad = [k for k in conf if k not in known]
        if bad:
            raise DshgsError(f"classical backend: unknown param(s) {bad}; known: {sorted(known)}")
        self.cfg = ClassicalConfig(**conf)

    def run(self, frames: list[np.ndarray], progress=lambda it, **kw: it, log=None) -> MaskResult:
        """frames: list of uint8 RGB [H,W,3] (same size). Returns ids [T,H,W] uint32."""
        check_frames(frames)
        cfg = self.cfg
        orb = cv2.ORB_create(cfg.orb_features)
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
        grays = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
        feats: dict[int, tuple] = {}

        def orb_of(i):
            if i not in feats:
                feats.clear() if len(feats) > 3 else None
                feats[i] = orb.detectAndCompute(grays[i], None)
            return feats[i]
        T = len(frames)
        h, w = frames[0].shape[:2]
        ids = np.zeros((T, h, w), np.uint32)
        next_id = 1
        prev_ids = None
        prev_gray = None
        for t in progress(range(T), total=T, desc="classical masks"):
            img = frames[t]
            gray = grays[t]
            if int(gray.max()) - int(gray.min()) < 3:  # flat frame: nothing to segment
                ids[t] = 0
                prev_ids, prev_gray = ids[t].astype(np.int64), gray
                continue
            lab = _lab(img)
            sp = superpixels(lab, cfg)
            n_sp = int(sp.max()) + 1
            warped = None
            prior = None
            H = None
            if t > 0:
                H = background_homography(orb_of(t - 1), orb_of(t))  # prev -> current
            nb = t - 1 if t > 0 else t + 1
            flow = dis.calc(gray, grays[nb], None)  # this frame -> neighbour, px
            Hn = background_homography(orb_of(t), orb_of(nb)) if t == 0 else (
                np.linalg.inv(H) if H is not None else None)  # this frame -> neighbour
            motion = motion_residual(flow, Hn) if cfg.motion_weight > 0 else None
            if prev_ids is not None and prev_ids.any():
                warped = pull_ids(prev_ids, flow) if cfg.track_by_flow else _warp_ids(prev_ids, H)
                prior, _ = _majority(sp, warped, n_sp)
            reg = merge_regions(lab, sp, prior, cfg, motion)
            R = int(reg.max()) + 1
            out = np.zeros(R, np.int64)
            if warped is not None:
                best, frac = _majority(reg, warped, R)
                keep = frac > cfg.match_frac
                # each previous id goes to the region it covers most; further regions join it only
                # when their colour matches that region (a piece of background uncovered behind a
                # moving object gets the object's id from the flow, but not its colour)
                area = np.bincount(reg.ravel(), minlength=R).astype(np.float64)
                mean = np.stack([np.bincount(reg.ravel(), weights=lab[..., c].ravel(), minlength=R)
                                 for c in range(3)], 1) / np.maximum(area, 1)[:, None]
                primary: dict[int, int] = {}
                for r in np.argsort(-(frac * area), kind="stable"):
                    if not keep[r]:
                        continue
                    p = int(best[r])
                    if p not in primary:
                        primary[p] = r
                        out[r] = p
                    elif np.linalg.norm(mean[r] - mean[primary[p]]) < cfg.join_colour:
                        out[r] = p
            for r in np.nonzero(out == 0)[0]:
                out[r] = next_id
                next_id += 1
            cur = out[reg]
            ids[t] = cur.astype(np.uint32)
            prev_ids, prev_gray = cur, gray
        return MaskResult.from_ids(ids, backend=self.name, config=asdict(cfg))
