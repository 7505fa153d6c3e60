"""Exact point matches of a synth scene, in stage 02's pair format, for tests of what reads
matches (the rigidity fit) apart from any matcher.

    pairs, id_maps = exact_pairs(spec, delta=1, per_box=600, ground=600, noise_px=0.0)

Every moving box and the ground carry a fixed set of surface points ("features"). A
box's points sit at fixed fractions of its half extents on its faces, so a deforming box
(per-frame `halves`) carries them with its surface (material points); a rigid box's
points are fixed in its frame. A point is matched between frames i and j = i + delta when
it is seen in both: its face turns towards the camera and the ray caster's object id at
its pixel is its object (nothing in front of it). `id_maps` are the object ids of
`render.object_ids` (the perfect instances; a part merged into its object), one per frame. Matches get independent
Gaussian noise of `noise_px` per coordinate (a matcher's jitter).
"""
from __future__ import annotations

import numpy as np

from .geometry import project
from .render import object_ids
from .scenes import SceneSpec

GROUND_ID = 1  # object_ids numbers the planes first; the ground is the first plane


def box_features(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(unit [n,3] points on the faces of the cube [-1,1]^3, outward normals [n,3])."""
    axis = rng.integers(0, 3, n)
    sign = rng.choice([-1.0, 1.0], n)
    p = rng.uniform(-1.0, 1.0, (n, 3))
    p[np.arange(n), axis] = sign
    normal = np.zeros((n, 3))
    normal[np.arange(n), axis] = sign
    return p, normal


def mover_ids(spec: SceneSpec) -> list[int]:
    """The instance id of each mover: object_ids' (after the planes and the static boxes),
    a part (`part_of`) taking the id of the mover it belongs to."""
    base = len(spec.planes) + len(spec.static_boxes) + 1
    names = [m.name for m in spec.movers]
    return [base + (names.index(m.part_of) if m.part_of else k) for k, m in enumerate(spec.movers)]


def instance_maps(spec: SceneSpec) -> list[np.ndarray]:
    """object_ids per frame with every part merged into its object (perfect instances)."""
    base = len(spec.planes) + len(spec.static_boxes) + 1
    out = []
    for f in range(spec.frames):
        ids = object_ids(spec, f)
        for k, want in enumerate(mover_ids(spec)):
            ids[ids == base + k] = want
        out.append(ids)
    return out


def _world(spec: SceneSpec, k: int, unit: np.ndarray, normal: np.ndarray, frame: int):
    box = spec.movers[k]
    pose = box.pose(frame)
    X = (unit * box.half_at(frame)) @ pose[:3, :3].T + pose[:3, 3]
    return X, normal @ pose[:3, :3].T


def _seen(spec, frame, X, n, ids, want):
    eye = -spec.world_to_camera[frame][:3, :3].T @ spec.world_to_camera[frame][:3, 3]
    uv, z = project(spec.K, spec.world_to_camera[frame], X)
    H, W = ids.shape
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < W) & (uv[:, 1] < H)
    col = np.clip(uv[:, 0].astype(int), 0, W - 1)
    row = np.clip(uv[:, 1].astype(int), 0, H - 1)
    facing = np.einsum("ij,ij->i", n, eye - X) > 0
    return uv, inside & facing & (ids[row, col] == want)


def exact_pairs(spec: SceneSpec, delta: int = 1, per_box: int = 600, ground: int = 600,
                noise_px: float = 0.0, seed: int = 0) -> tuple[list[dict], list[np.ndarray]]:
    """(pairs [{"i", "j", "ptsA", "ptsB", "certainty"}], id_maps [F] int32 [H,W])."""
    rng = np.random.default_rng(seed)
    F = spec.frames
    ids = instance_maps(spec)
    feats = []  # (world points per frame fn, normals fn, id)
    for k, want in zip(range(len(spec.movers)), mover_ids(spec)):
        unit, nrm = box_features(per_box, rng)
        feats.append((lambda f, k=k, u=unit, m=nrm: _world(spec, k, u, m, f), want))
    g = np.column_stack([rng.uniform(-8, 8, ground), rng.uniform(-12, 14, ground), np.zeros(ground)])
    up = np.tile([0.0, 0.0, 1.0], (ground, 1))
    feats.append((lambda f: (g, up), GROUND_ID))
    seen = {}
    for f in range(F):
        for q, (fn, want) in enumerate(feats):
            X, n = fn(f)
            seen[f, q] = _seen(spec, f, X, n, ids[f], want)
    pairs = []
    for i in range(F - delta):
        j = i + delta
        a, b = [], []
        for q in range(len(feats)):
            (ua, va), (ub, vb) = seen[i, q], seen[j, q]
            both = va & vb
            a.append(ua[both])
            b.append(ub[both])
        a, b = np.concatenate(a), np.concatenate(b)
        if noise_px > 0:
            a = a + rng.normal(0.0, noise_px, a.shape)
            b = b + rng.normal(0.0, noise_px, b.shape)
        pairs.append({"i": i, "j": j, "ptsA": a.astype(np.float32), "ptsB": b.astype(np.float32),
                      "certainty": np.ones(len(a), np.float32)})
    return pairs, ids
