"""Pure-PyTorch tile compositor: the fallback when the compiled kernel is unavailable
(or DSHGS_RASTER=torch), and a second, independent implementation for the tests.

Same rules as `cpu_kernel.cpp` (see there), vectorised over tiles: the (tile, Gaussian)
intersections are sorted by tile then depth, tiles are grouped into chunks of similar
list length, and each chunk is composited in windows of its depth-sorted lists with the
transmittance (and a "done" flag) carried from window to window. Every window runs
under activation checkpointing (`_Recompute`), so memory stays bounded by one window (about
`max_pairs` pixel-Gaussian pairs) for any number of Gaussians; the backward is autograd.
"""
from __future__ import annotations

import torch
from torch import Tensor

TILE = 16
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4


def _pixel_range(centre: Tensor, r: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """Pixel index range [lo, hi] whose centres lie within [centre - r, centre + r]."""
    c = centre.double()
    lo = torch.ceil(c - r.double() - 0.5).clamp(min=0, max=size)
    hi = torch.floor(c + r.double() - 0.5).clamp(min=-1, max=size - 1)
    return lo.long(), hi.long()


@torch.no_grad()
def bin_gaussians(means2d: Tensor, radii: Tensor, depths: Tensor, width: int, height: int):
    """Intersections sorted by (camera, tile, depth).

    Returns flat_ids [M] (index into the flattened [C*N] Gaussians), tile_ids [M]
    (global tile index c * n_tiles + ty * tiles_x + tx) and n_tiles per camera.
    """
    C, N = depths.shape
    dev = means2d.device
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    n_tiles = tiles_x * tiles_y
    x0, x1 = _pixel_range(means2d[..., 0], radii[..., 0], width)
    y0, y1 = _pixel_range(means2d[..., 1], radii[..., 1], height)
    ok = (radii > 0).all(-1) & (x0 <= x1) & (y0 <= y1)
    tx0, ty0 = x0 // TILE, y0 // TILE
    ntx = torch.where(ok, x1 // TILE - tx0 + 1, 0)
    nty = torch.where(ok, y1 // TILE - ty0 + 1, 0)
    count = (ntx * nty).reshape(-1)  # [C*N]
    # depth order inside each camera: stable sort by depth, then by camera
    flat_depth = depths.detach().reshape(-1)
    order = torch.argsort(flat_depth, stable=True)
    cam = torch.arange(C, device=dev).repeat_interleave(N)
    order = order[torch.argsort(cam[order], stable=True)]
    cnt_sorted = count[order]
    gid = order.repeat_interleave(cnt_sorted)  # [M]
    M = gid.numel()
    if M == 0:
        empty = torch.zeros(0, dtype=torch.long, device=dev)
        return empty, empty, n_tiles
    starts = torch.cumsum(cnt_sorted, 0) - cnt_sorted
    r = torch.arange(M, device=dev) - starts.repeat_interleave(cnt_sorted)
    ntx_g = ntx.reshape(-1)[gid]
    tx = tx0.reshape(-1)[gid] + r % ntx_g
    ty = ty0.reshape(-1)[gid] + r // ntx_g
    tile_ids = (gid // N) * n_tiles + ty * tiles_x + tx
    perm = torch.argsort(tile_ids, stable=True)
    return gid[perm], tile_ids[perm], n_tiles


def _window(T0, done, px, py, u, v, a, b, c, op, col, valid):
    """Composite one window of depth-sorted Gaussians onto a chunk of tiles.

    T0, done [t,P]; px, py [t,P] pixel centres; u..op, valid [t,L]; col [t,L,D].
    Returns colour [t,P,D], T [t,P], done [t,P].
    """
    dx = u[:, None, :] - px[:, :, None]  # [t,P,L]
    dy = v[:, None, :] - py[:, :, None]
    power = -0.5 * (a[:, None, :] * dx * dx + c[:, None, :] * dy * dy) - b[:, None, :] * dx * dy
    # the floor keeps exp out of the denormal range (100x slower arithmetic); any power
    # below about -5.6 is skipped by the 1/255 rule anyway
    alpha = (op[:, None, :] * torch.exp(power.clamp(min=-60.0, max=0.0))).clamp(max=ALPHA_MAX)
    keep = (power <= 0) & (alpha >= ALPHA_MIN) & valid[:, None, :]
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    one_m = 1.0 - alpha
    T_after = T0[..., None] * torch.cumprod(one_m, -1)
    incl = (T_after >= T_MIN) & ~done[..., None]
    f = torch.where(incl, one_m, torch.ones_like(one_m))
    prod = torch.cumprod(f, -1)
    excl = torch.cat([torch.ones_like(prod[..., :1]), prod[..., :-1]], -1)
    w = torch.where(incl, alpha * excl, torch.zeros_like(alpha)) * T0[..., None]
    colour = torch.einsum("tpl,tld->tpd", w, col)
    T = T0 * prod[..., -1]
    done = done | (T_after[..., -1] < T_MIN)
    return colour, T, done


class _Recompute(torch.autograd.Function):
    """Activation checkpointing for `_window`: keep only its inputs, recompute in the
    backward. (torch.utils.checkpoint does the same but costs seconds on first use.)"""

    @staticmethod
    def forward(ctx, *args):
        ctx.save_for_backward(*args)
        with torch.no_grad():
            colour, T, done = _window(*args)
        ctx.mark_non_differentiable(done)
        return colour, T, done

    @staticmethod
    def backward(ctx, g_colour, g_T, _g_done):
        args = ctx.saved_tensors
        with torch.enable_grad():
            inp = [a.detach().requires_grad_(a.is_floating_point() and need)
                   for a, need in zip(args, ctx.needs_input_grad)]
            colour, T, _ = _window(*inp)
            wrt = [a for a in inp if a.requires_grad]
            grads = iter(torch.autograd.grad((colour, T), wrt, (g_colour, g_T),
                                             allow_unused=True)) if wrt else iter(())
        return tuple(next(grads) if a.requires_grad else None for a in inp)


def composite(
    means2d: Tensor,  # [C,N,2]
    conics: Tensor,  # [C,N,3]
    colors: Tensor,  # [C,N,D]
    opacities: Tensor,  # [C,N]
    radii: Tensor,  # [C,N,2] int
    depths: Tensor,  # [C,N]
    width: int,
    height: int,
    max_pairs: int = 1 << 21,
) -> tuple[Tensor, Tensor]:
    """Returns colours [C,H,W,D] (no background) and alphas [C,H,W,1]."""
    C, N, D = colors.shape
    dev, dt = colors.device, colors.dtype
    flat_ids, tile_ids, n_tiles = bin_gaussians(means2d, radii, depths, width, height)
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    P = TILE * TILE
    total_tiles = C * n_tiles

    m2 = means2d.reshape(-1, 2)
    con = conics.reshape(-1, 3)
    colf = colors.reshape(-1, D)
    opf = opacities.reshape(-1)

    lengths = torch.bincount(tile_ids, minlength=total_tiles) if tile_ids.numel() else \
        torch.zeros(total_tiles, dtype=torch.long, device=dev)
    offsets = torch.cumsum(lengths, 0) - lengths
    busy = torch.nonzero(lengths > 0).flatten()
    busy = busy[torch.argsort(lengths[busy], descending=True, stable=True)]
    lens_cpu = lengths[busy].tolist()

    # pixel centres of every tile slot (COLMAP convention: index + 0.5)
    loc = torch.arange(P, device=dev)
    lx, ly = (loc % TILE).to(dt), (loc // TILE).to(dt)

    out_tiles, out_col, out_T = [], [], []
    i = 0
    while i < len(busy):
        Lmax = lens_cpu[i]
        Lw = max(1, min(Lmax, max_pairs // P))
        nt = max(1, min(len(busy) - i, max_pairs // (P * Lw)))
        tiles = busy[i:i + nt]
        i += nt
        tloc = tiles % n_tiles
        px = ((tloc % tiles_x) * TILE).to(dt)[:, None] + lx[None] + 0.5
        py = ((tloc // tiles_x) * TILE).to(dt)[:, None] + ly[None] + 0.5
        T = torch.ones(nt, P, dtype=dt, device=dev)
        done = torch.zeros(nt, P, dtype=torch.bool, device=dev)
        acc = torch.zeros(nt, P, D, dtype=dt, device=dev)
        for l0 in range(0, Lmax, Lw):
            pos = l0 + torch.arange(Lw, device=dev)
            valid = pos[None, :] < lengths[tiles][:, None]
            idx = torch.where(valid, offsets[tiles][:, None] + pos[None, :], 0)
            g = flat_ids[idx] if flat_ids.numel() else idx
            mu, cn = m2[g], con[g]
            args = (T, done, px, py, mu[..., 0], mu[..., 1], cn[..., 0], cn[..., 1], cn[..., 2],
                    opf[g], colf[g], valid)
            if torch.is_grad_enabled():
                colour, T, done = _Recompute.apply(*args)
            else:
                colour, T, done = _window(*args)
            acc = acc + colour
            if bool(done.all()):
                break
        out_tiles.append(tiles)
        out_col.append(acc)
        out_T.append(T)

    col_tiles = torch.zeros(total_tiles, P, D, dtype=dt, device=dev)
    T_tiles = torch.ones(total_tiles, P, dtype=dt, device=dev)
    if out_tiles:
        idx = torch.cat(out_tiles)
        col_tiles = col_tiles.index_put((idx,), torch.cat(out_col))
        T_tiles = T_tiles.index_put((idx,), torch.cat(out_T))

    def to_image(x: Tensor) -> Tensor:
        x = x.reshape(C, tiles_y, tiles_x, TILE, TILE, -1).permute(0, 1, 3, 2, 4, 5)
        return x.reshape(C, tiles_y * TILE, tiles_x * TILE, -1)[:, :height, :width]

    return to_image(col_tiles), 1.0 - to_image(T_tiles[..., None])
