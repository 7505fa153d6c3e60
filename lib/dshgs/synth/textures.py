"""Procedural surface textures: multi-octave value noise under a hard-edged pattern.

A texture maps surface coordinates `uv [N,2]` (metres, in the surface's own frame,
so a texture moves rigidly with its object) to an albedo `[N,3]` in [0,1].

The hard-edged pattern (tiles with grout, bricks with mortar, or stripes of random
brightness) gives SIFT corners to find; the value noise (five octaves, the finest
about 6 cm, 2-3 pixels at 5 m for a 256-wide 60-degree view) gives photometric
fitting gradients everywhere, not only at pattern edges.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LATTICE = 256  # side of the random value lattice; coordinates wrap every LATTICE cells
KINDS = ("tiles", "bricks", "stripes")


@dataclass
class Texture:
    """One surface's texture.

    kind:    "tiles" | "bricks" | "stripes"
    color_a: [3] albedo where the noise is 0
    color_b: [3] albedo where the noise is 1
    cell:    pattern size in metres (tile side, brick length, stripe width)
    noise_cell: size in metres of the coarsest noise octave
    table:   [LATTICE, LATTICE] float64 in [0,1], the value-noise lattice
    offset:  [2] metres added to uv so that surfaces sharing a table look different
    """

    kind: str
    color_a: np.ndarray
    color_b: np.ndarray
    cell: float
    noise_cell: float
    table: np.ndarray
    offset: np.ndarray

    def __post_init__(self) -> None:
        self._flat = padded_lattice(self.table)

    def describe(self) -> dict:
        """JSON-friendly summary (the lattice itself is reproducible from the seed)."""
        return {"kind": self.kind, "color_a": self.color_a.tolist(),
                "color_b": self.color_b.tolist(), "cell": self.cell,
                "noise_cell": self.noise_cell}

    def albedo(self, uv: np.ndarray) -> np.ndarray:
        """Albedo [N,3] in [0,1] at surface coordinates uv [N,2] (metres)."""
        u = uv[:, 0] + self.offset[0]
        v = uv[:, 1] + self.offset[1]
        n = fbm(self._flat, u / self.noise_cell, v / self.noise_cell, octaves=5)
        base = self.color_a[None, :] + (self.color_b - self.color_a)[None, :] * n[:, None]
        shade = pattern(self.kind, self._flat, u / self.cell, v / self.cell)
        shade *= spots(self._flat, u / (1.2 * self.cell), v / (1.2 * self.cell))
        return base * shade[:, None]


def random_texture(rng: np.random.Generator, table: np.ndarray, kind: str | None = None,
                   cell: float | None = None, hue: float | None = None) -> Texture:
    """A texture with random colours, drawn from `rng` (deterministic by its seed).

    hue in [0,1) fixes the colour family (used to make moving objects stand out);
    None draws a muted colour.
    """
    if kind is None:
        kind = KINDS[int(rng.integers(len(KINDS)))]
    if cell is None:
        cell = float(rng.uniform(0.25, 0.6))
    if hue is None:
        color_a = _hsv(float(rng.uniform()), float(rng.uniform(0.15, 0.45)),
                       float(rng.uniform(0.75, 0.95)))
    else:
        color_a = _hsv(hue, float(rng.uniform(0.55, 0.8)), float(rng.uniform(0.8, 0.95)))
    # color_b: darker and hue-shifted, so the noise shows in every channel
    shift = float(rng.uniform(-0.08, 0.08))
    color_b = _hsv((_rgb_hue(color_a) + shift) % 1.0, float(rng.uniform(0.3, 0.7)),
                   float(rng.uniform(0.33, 0.58)))
    return Texture(kind=kind, color_a=color_a, color_b=color_b, cell=cell,
                   noise_cell=float(rng.uniform(0.8, 1.2)), table=table,
                   offset=rng.uniform(0, LATTICE * 0.5, size=2))


def value_noise(table: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Smooth value noise [N] in [0,1]: the lattice bilinearly blended with smoothstep.

    table: [LATTICE, LATTICE] or, faster, `padded_lattice(table)`. u, v [N] are in
    lattice cells; integer points (i, j) take table[i mod LATTICE, j mod LATTICE].
    """
    flat = table if table.ndim == 1 else padded_lattice(table)
    iu = np.floor(u)
    iv = np.floor(v)
    fu = u - iu
    fv = v - iv
    fu = fu * fu * (3.0 - 2.0 * fu)
    fv = fv * fv * (3.0 - 2.0 * fv)
    # one flat gather per corner; the padding holds the wrapped row/column i+1, j+1
    k = (iu.astype(np.int64) & (LATTICE - 1)) * (LATTICE + 1) + (iv.astype(np.int64)
                                                                  & (LATTICE - 1))
    v00 = flat.take(k)
    v10 = flat.take(k + (LATTICE + 1))
    v01 = flat.take(k + 1)
    v11 = flat.take(k + (LATTICE + 2))
    top = v00 + (v10 - v00) * fu
    bottom = v01 + (v11 - v01) * fu
    return top + (bottom - top) * fv


def padded_lattice(table: np.ndarray) -> np.ndarray:
    """[(LATTICE+1)**2] flat copy of table [LATTICE, LATTICE] with a wrapped extra row
    and column, so that value_noise needs no modulo for the i+1, j+1 corners."""
    return np.pad(table, ((0, 1), (0, 1)), mode="wrap").ravel()


def fbm(table: np.ndarray, u: np.ndarray, v: np.ndarray, octaves: int = 5,
        persistence: float = 0.7) -> np.ndarray:
    """Fractal sum of `octaves` value-noise octaves [N] in [0,1].

    table as in value_noise. Each octave doubles the frequency; persistence 0.7 (not
    the usual 0.5) keeps the fine octaves strong enough to be seen after 2x2
    supersampling. Octaves are rotated against each other so lattice axes do not
    line up into a grid.
    """
    total = np.zeros_like(u)
    weight_sum = 0.0
    weight = 1.0
    c, s = np.cos(0.5), np.sin(0.5)
    for octave in range(octaves):
        total += weight * value_noise(table, u + 17.0 * octave, v + 31.0 * octave)
        weight_sum += weight
        weight *= persistence
        u, v = 2.0 * (c * u - s * v), 2.0 * (s * u + c * v)
    return total / weight_sum


def pattern(kind: str, flat: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Brightness factor [N] in (0,1] of a hard-edged pattern; u, v in pattern cells.

    flat: `padded_lattice(table)`, whose values give each cell its brightness.
    """
    if kind == "tiles":
        return _cells(flat, u, v, line=0.06)
    if kind == "bricks":
        row = np.floor(v * 2.0)  # bricks are half as tall as long
        return _cells(flat, u + 0.5 * (row % 2), v * 2.0, line=0.07)
    if kind == "stripes":
        k = np.floor(u + 0.35 * v).astype(np.int64)
        return 0.45 + 0.55 * flat.take(((k * 7 + 3) & (LATTICE - 1)) * (LATTICE + 1) + 101)
    raise ValueError(f"unknown texture kind {kind!r}; use one of {KINDS}")


def spots(flat: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Brightness factor [N]: one disc of random place, size and tone per cell.

    u, v in spot cells; the spot grid is turned 0.6 rad against the pattern so they do
    not line up. Blobs of varied size are what SIFT's detector responds to best, and
    their random layout makes descriptors distinctive where grout grids repeat.
    """
    c, s = np.cos(0.6), np.sin(0.6)
    u, v = c * u - s * v + 0.37, s * u + c * v + 0.71
    iu = np.floor(u)
    iv = np.floor(v)
    k = (((iu.astype(np.int64) * 11 + 29) & (LATTICE - 1)) * (LATTICE + 1)
         + ((iv.astype(np.int64) * 5 + 17) & (LATTICE - 1)))
    cu = 0.25 + 0.5 * flat.take(k)
    cv = 0.25 + 0.5 * flat.take(k + 1)
    radius = 0.1 + 0.25 * flat.take(k + 2)
    tone = 0.35 + 1.0 * flat.take(k + 3)  # darker or lighter than the surface
    inside = (u - iu - cu) ** 2 + (v - iv - cv) ** 2 < radius * radius
    return np.where(inside, tone, 1.0)


def _cells(flat: np.ndarray, u: np.ndarray, v: np.ndarray, line: float) -> np.ndarray:
    """Cells of random brightness separated by dark lines `line` cells wide."""
    iu = np.floor(u)
    iv = np.floor(v)
    k = (((iu.astype(np.int64) * 7 + 3) & (LATTICE - 1)) * (LATTICE + 1)
         + ((iv.astype(np.int64) * 13 + 5) & (LATTICE - 1)))
    brightness = 0.55 + 0.45 * flat.take(k)
    on_line = ((u - iu) < line) | ((v - iv) < line)
    return np.where(on_line, 0.3, brightness)


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    """HSV (each in [0,1]) to RGB [3] float64."""
    i = int(h * 6.0) % 6
    f = h * 6.0 - int(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


def _rgb_hue(rgb: np.ndarray) -> float:
    r, g, b = rgb
    mx, mn = max(rgb), min(rgb)
    if mx == mn:
        return 0.0
    if mx == r:
        h = ((g - b) / (mx - mn)) % 6
    elif mx == g:
        h = (b - r) / (mx - mn) + 2
    else:
        h = (r - g) / (mx - mn) + 4
    return float(h / 6.0)
