"""Procedural surface textures: multi-octave value noise under a hard-edged pattern.

A texture maps surface coordinates `uv [N,2]` (metres, in the surface's own frame,
so a texture moves rigidly with its object) to an albedo `[N,3]` in [0,1].

The hard-edged pattern (tiles with grout, bricks with mortar, or stripes of random
brightness) gives SIFT corners to find; the value noise (finest cell 3 cm, about one
pixel at 7 m for a 256-wide 60-degree view) gives photometric fitting gradients
everywhere, not only at pattern edges.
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

    def describe(self) -> dict:
        """JSON-friendly summary (the lattice itself is reproducible from the seed)."""
        return {"kind": self.kind, "color_a": self.color_a.tolist(),
                "color_b": self.color_b.tolist(), "cell": self.cell,
                "noise_cell": self.noise_cell}

    def albedo(self, uv: np.ndarray) -> np.ndarray:
        """Albedo [N,3] in [0,1] at surface coordinates uv [N,2] (metres)."""
        u = uv[:, 0] + self.offset[0]
        v = uv[:, 1] + self.offset[1]
        n = fbm(self.table, u / self.noise_cell, v / self.noise_cell, octaves=6)
        base = self.color_a[None, :] + (self.color_b - self.color_a)[None, :] * n[:, None]
        return base * pattern(self.kind, self.table, u / self.cell, v / self.cell)[:, None]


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
                   float(rng.uniform(0.25, 0.45)))
    return Texture(kind=kind, color_a=color_a, color_b=color_b, cell=cell,
                   noise_cell=float(rng.uniform(0.8, 1.2)), table=table,
                   offset=rng.uniform(0, LATTICE * 0.5, size=2))


def value_noise(table: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Smooth value noise [N] in [0,1]: the lattice bilinearly blended with smoothstep.

    u, v [N] are in lattice cells; integer points take the table's values.
    """
    iu = np.floor(u)
    iv = np.floor(v)
    fu = u - iu
    fv = v - iv
    fu = fu * fu * (3.0 - 2.0 * fu)
    fv = fv * fv * (3.0 - 2.0 * fv)
    i0 = iu.astype(np.int64) & (LATTICE - 1)
    j0 = iv.astype(np.int64) & (LATTICE - 1)
    i1 = (i0 + 1) & (LATTICE - 1)
    j1 = (j0 + 1) & (LATTICE - 1)
    top = table[i0, j0] + (table[i1, j0] - table[i0, j0]) * fu
    bottom = table[i0, j1] + (table[i1, j1] - table[i0, j1]) * fu
    return top + (bottom - top) * fv


def fbm(table: np.ndarray, u: np.ndarray, v: np.ndarray, octaves: int = 6,
        persistence: float = 0.7) -> np.ndarray:
    """Fractal sum of `octaves` value-noise octaves [N] in [0,1].

    Each octave doubles the frequency; persistence 0.7 (not the usual 0.5) keeps the
    fine octaves strong enough to be seen after 2x2 supersampling. Octaves are
    rotated against each other so lattice axes do not line up into a grid.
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


def pattern(kind: str, table: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Brightness factor [N] in (0,1] of a hard-edged pattern; u, v in pattern cells."""
    if kind == "tiles":
        return _cells(table, u, v, line=0.06)
    if kind == "bricks":
        row = np.floor(v * 2.0)  # bricks are half as tall as long
        return _cells(table, u + 0.5 * (row % 2), v * 2.0, line=0.07)
    if kind == "stripes":
        k = np.floor(u + 0.35 * v).astype(np.int64)
        return 0.45 + 0.55 * table[(k * 7 + 3) & (LATTICE - 1), 101]
    raise ValueError(f"unknown texture kind {kind!r}; use one of {KINDS}")


def _cells(table: np.ndarray, u: np.ndarray, v: np.ndarray, line: float) -> np.ndarray:
    """Cells of random brightness separated by dark lines `line` cells wide."""
    iu = np.floor(u)
    iv = np.floor(v)
    brightness = 0.55 + 0.45 * table[(iu.astype(np.int64) * 7 + 3) & (LATTICE - 1),
                                     (iv.astype(np.int64) * 13 + 5) & (LATTICE - 1)]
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
