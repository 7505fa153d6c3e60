"""The ray caster: one frame of a SceneSpec, with and without its moving objects.

Rays are cast together (vectorised numpy, float64, in cache-sized chunks of pixels),
with per-primitive plane and slab intersections. Each pixel gets S x S supersamples
(antialiasing) plus one ray through its centre (depth). Shading is Lambertian with
ambient; shadow rays go towards the directional light and only boxes cast shadows.

The frame is built *from* the background: every sample starts with the colour it has
in the static scene, and only samples that see a moving object, or that a moving
object shades from the light, are re-shaded. So outside `mask | shadow` the frame
equals the background bit for bit, by construction.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import (box_surface, camera_ray_candidates, intersect_box, intersect_plane,
                       parallel_frame, parallel_ray_candidates, pixel_rays, plane_uv)
from .scenes import Box, Plane, SceneSpec

# Shadow rays start this far (metres) off the surface, along its normal, so a surface
# does not shadow itself.
SHADOW_BIAS = 1e-4
CHUNK_RAYS = 16384


@dataclass
class FrameRender:
    """One rendered frame; all arrays [H,W,...], row-major like images.

    rgb, background: float32 [H,W,3] in [0,1]; background has no moving objects and
        no shadows of them.
    mask:   bool [H,W], a moving object is seen by at least one supersample.
    shadow: bool [H,W], at least one supersample sees the static scene where a moving
        object blocks the light (and nothing static already does).
    depth:  float32 [H,W], z-depth (metres) of the frame at the pixel centre.
    background_depth: float32 [H,W], the same for the static scene.
    """

    rgb: np.ndarray
    background: np.ndarray
    mask: np.ndarray
    shadow: np.ndarray
    depth: np.ndarray
    background_depth: np.ndarray


def subsample_offsets(per_side: int) -> np.ndarray:
    """[per_side**2, 2] offsets inside a pixel of a regular grid of supersamples."""
    g = (np.arange(per_side) + 0.5) / per_side
    return np.stack(np.meshgrid(g, g, indexing="xy"), axis=-1).reshape(-1, 2)


def render_frame(spec: SceneSpec, index: int, samples_per_side: int = 2) -> FrameRender:
    """Render frame `index` of `spec` (see FrameRender)."""
    H, W = spec.height, spec.width
    S = samples_per_side * samples_per_side
    offsets = np.concatenate([subsample_offsets(samples_per_side), [[0.5, 0.5]]])
    origin, dirs = pixel_rays(spec.K, spec.world_to_camera[index], W, H, offsets)
    dirs = dirs.reshape(H * W, S + 1, 3)
    # Rays go through in chunks of whole pixels: numpy is several times faster when
    # its temporaries stay in the CPU cache (~16k rays; measured 3.5x on the noise).
    chunk = max(1, CHUNK_RAYS // (S + 1))
    parts = [_render_rays(spec, index, origin, dirs[i:i + chunk]) for i in range(0, H * W, chunk)]
    frame, background, covered, shadowed, depth, bg_depth = (
        np.concatenate([p[k] for p in parts]) for k in range(6))

    def image(samples: np.ndarray) -> np.ndarray:
        return np.clip(samples.reshape(H, W, S, 3).mean(axis=2), 0.0, 1.0).astype(np.float32)

    return FrameRender(rgb=image(frame), background=image(background),
                       mask=covered.reshape(H, W, S).any(axis=2),
                       shadow=shadowed.reshape(H, W, S).any(axis=2),
                       depth=depth.reshape(H, W).astype(np.float32),
                       background_depth=bg_depth.reshape(H, W).astype(np.float32))


def object_ids(spec: SceneSpec, index: int) -> np.ndarray:
    """int32 [H,W]: which object each pixel centre of frame `index` sees, numbered from 1:
    the planes, then the static boxes, then the movers, in the scene's order (0: nothing).
    What a perfect instance segmenter would give: tests and benchmarks use it to measure
    stage 04's verification apart from stage 01's instances."""
    H, W = spec.height, spec.width
    origin, dirs = pixel_rays(spec.K, spec.world_to_camera[index], W, H, np.array([[0.5, 0.5]]))
    statics: list[Plane | Box] = [*spec.planes, *spec.static_boxes]
    t_s, id_s = _nearest(statics, [None] * len(spec.planes) + [b.pose(index) for b in spec.static_boxes],
                         origin, dirs)
    ids = np.where(id_s >= 0, id_s + 1, 0)
    if spec.movers:
        movers = [m.at(index) for m in spec.movers]
        t_m, id_m = _nearest(movers, [m.pose(0) for m in movers], origin, dirs)
        ids = np.where(t_m < t_s, id_m + 1 + len(statics), ids)
    return ids.reshape(H, W).astype(np.int32)


def _render_rays(spec: SceneSpec, index: int, origin: np.ndarray, dirs: np.ndarray
                 ) -> tuple[np.ndarray, ...]:
    """Shade the rays of P pixels from `origin` [3]: dirs [P,S+1,3] holds each pixel's S
    supersample directions, then its centre direction (used for depth only).

    Returns, for the N = P*S supersamples: frame [N,3], background [N,3], covered [N]
    (sees a moving object), shadowed [N] (a moving object shades it); and for the P
    centres: depth [P], background depth [P].
    """
    P, S = dirs.shape[0], dirs.shape[1] - 1
    light = spec.light
    statics: list[Plane | Box] = [*spec.planes, *spec.static_boxes]
    static_poses = [None] * len(spec.planes) + [b.pose(index) for b in spec.static_boxes]
    movers = [m.at(index) for m in spec.movers]  # this frame's pose and half extents
    mover_poses = [m.pose(0) for m in movers]
    sample_dirs = dirs[:, :S].reshape(-1, 3)

    # --- static scene (the background); centre rays ride along for depth -------------
    t_all, id_all = _nearest(statics, static_poses, origin, dirs.reshape(-1, 3))
    t_all, id_all = t_all.reshape(P, S + 1), id_all.reshape(P, S + 1)
    t_static, id_static = t_all[:, :S].ravel(), id_all[:, :S].ravel()
    bg_depth = t_all[:, S]
    points = origin + t_static[:, None] * sample_dirs
    albedo, normal = _surface(statics, static_poses, id_static, points)
    ndotl = np.maximum(normal @ light, 0.0)
    # one pass of shadow rays answers both: does a static box / a moving box block?
    blocked_by = _blocked(points, normal, light, [spec.static_boxes, movers], index,
                          ndotl > 0)
    lit_static = ~blocked_by[0]
    background = albedo * (spec.ambient + spec.diffuse * (ndotl * lit_static))[:, None]
    if spec.sky is not None:  # a ray that hits nothing sees the sky, unlit and at infinity
        background[id_static < 0] = spec.sky
    frame = background.copy()
    covered = np.zeros(len(sample_dirs), dtype=bool)
    shadowed = np.zeros(len(sample_dirs), dtype=bool)
    depth = bg_depth
    if not movers:
        return frame, background, covered, shadowed, depth, bg_depth

    # --- moving objects: samples that see one ---------------------------------------
    t_all, id_all = _nearest(movers, mover_poses, origin, dirs.reshape(-1, 3))
    t_all, id_all = t_all.reshape(P, S + 1), id_all.reshape(P, S + 1)
    t_mover, id_mover = t_all[:, :S].ravel(), id_all[:, :S].ravel()
    depth = np.minimum(bg_depth, t_all[:, S])
    covered = t_mover < t_static
    if covered.any():
        m_dirs = sample_dirs[covered]
        m_points = origin + t_mover[covered][:, None] * m_dirs
        m_albedo, m_normal = _surface(movers, mover_poses, id_mover[covered], m_points)
        m_ndotl = np.maximum(m_normal @ light, 0.0)
        m_lit = ~_blocked(m_points, m_normal, light, [[*spec.static_boxes, *movers]],
                          index, m_ndotl > 0)[0]
        frame[covered] = m_albedo * (spec.ambient + spec.diffuse * m_ndotl * m_lit)[:, None]
    # --- static samples, otherwise lit, that a moving object shades from the light -----
    shadowed = blocked_by[1] & ~covered & lit_static
    frame[shadowed] = albedo[shadowed] * spec.ambient
    return frame, background, covered, shadowed, depth, bg_depth


def _nearest(prims: list, poses: list, origin: np.ndarray, dirs: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit t [N] (inf: none) and the index [N] (-1: none) of the primitive hit,
    for rays from one origin [3] along dirs [N,3]."""
    best_t = np.full(len(dirs), np.inf)
    best_id = np.full(len(dirs), -1, dtype=np.int64)
    unit = None
    for k, (prim, pose) in enumerate(zip(prims, poses)):
        if isinstance(prim, Plane):
            t = intersect_plane(origin, dirs, prim.point, prim.normal)
            if np.isfinite(prim.z_max):  # a wall of finite height: above it the ray goes on
                with np.errstate(invalid="ignore"):
                    t = np.where(origin[2] + t * dirs[:, 2] <= prim.z_max, t, np.inf)
        else:
            if unit is None:
                unit = dirs / np.sqrt(np.einsum("ij,ij->i", dirs, dirs))[:, None]
            idx = camera_ray_candidates(origin, unit, pose[:3, 3], float(np.linalg.norm(prim.half)))
            t = intersect_box(origin, dirs, pose, prim.half, candidates=idx)
        closer = t < best_t
        best_t[closer] = t[closer]
        best_id[closer] = k
    return best_t, best_id


def _surface(prims: list, poses: list, ids: np.ndarray, points: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Albedo [N,3] and unit normal [N,3] at `points` [N,3] lying on prims[ids].

    A point that hit nothing (id -1: an exactly vertical ray, or the sky over walls of
    finite height) is black here; the caller gives it the scene's sky colour.
    """
    albedo = np.zeros_like(points)
    normal = np.zeros_like(points)
    # group the points by primitive with one sort instead of a mask per primitive
    order = np.argsort(ids, kind="stable")
    bounds = np.searchsorted(ids[order], np.arange(-1, len(prims) + 1))
    for k, (prim, pose) in enumerate(zip(prims, poses)):
        sel = order[bounds[k + 1]:bounds[k + 2]]
        if len(sel) == 0:
            continue
        p = points[sel]
        if isinstance(prim, Plane):
            n = np.broadcast_to(prim.normal, (len(sel), 3))
            uv = plane_uv(p, prim.point, prim.u_axis, prim.v_axis)
        else:
            n, uv = box_surface(p, pose, prim.half)
        normal[sel] = n
        albedo[sel] = prim.texture.albedo(uv)
    return albedo, normal


def _blocked(points: np.ndarray, normal: np.ndarray, light: np.ndarray,
             groups: list[list[Box]], index: int, where: np.ndarray) -> list[np.ndarray]:
    """Per group of boxes, bool [N]: `where` and a box of the group lies between the
    point and the light (frame `index`'s poses)."""
    out = [np.zeros(len(points), dtype=bool) for _ in groups]
    if not where.any():
        return out
    origins = points[where] + SHADOW_BIAS * normal[where]
    frame = parallel_frame(light)
    coords = np.ascontiguousarray(np.einsum("kj,nj->kn", frame, origins))
    for blocked, blockers in zip(out, groups):
        hit = np.zeros(len(origins), dtype=bool)
        for box in blockers:
            pose = box.pose(index)
            idx = parallel_ray_candidates(coords, frame, pose[:3, 3],
                                          float(np.linalg.norm(box.half)))
            hit |= np.isfinite(intersect_box(origins, light, pose, box.half, candidates=idx))
        blocked[where] = hit
    return out
