"""SPZ (Niantic's compressed Gaussian splat format, version 2): write and read.

    write_spz(path, layer) -> bytes written      read_spz(path) -> dict of float arrays

The published layout (nianticlabs/spz, `load-spz.cc`; the same in npm `spz-js`): a gzip
stream of a 16-byte header, magic 0x5053474e ("NGSP"), version u32 (2), point count u32,
SH degree u8, fractional bits u8, flags u8 (1 = antialiased), reserved u8; then, each a
block over all points: positions (3 x 24-bit signed fixed point, `fractional_bits`),
alphas (u8, sigmoid(opacity) x 255), colours (u8, SH DC x 0.15 x 255 + 127.5), scales (u8,
(log_scale + 10) x 16), rotations (u8 x 3: x, y, z of the unit quaternion with w >= 0,
x 127.5 + 127.5) and the SH beyond DC ([point][coefficient][channel], u8, x 128 + 128,
degree 1 in 5 bits and higher degrees in 4 bits, as Niantic's writer quantises).
Axes: SPZ stores RUB (x right, y up, z back: OpenGL, three.js), our PLY and world are RDF
(OpenCV: y down, z forward), as Niantic's converter assumes for a PLY. `encode` turns RDF
into RUB and `decode` back (y and z negated: a 180-degree turn about x, applied to the
positions, the rotations and the SH), so other SPZ viewers show the scene upright.

Written here (numpy + gzip) rather than through a library: Niantic's reference is C++
without a Python wheel, and the npm `spz-js` needs node at export time; tests hold this
file against spz-js's reader and writer (`.venv/web`, `make setup`) where it is installed
(spz-js converts no axes: it sees the file's own RUB values).
"""
from __future__ import annotations

import gzip
import math
import struct
from pathlib import Path

import numpy as np

from .. import io
from ..errors import DshgsError

MAGIC = 0x5053474E
VERSION = 2
COLOR_SCALE = 0.15
SH1_BITS, SH_REST_BITS = 5, 4
HEADER = struct.Struct("<IIIBBBB")
# RDF <-> RUB is S = diag(1, -1, -1). Rotations: S R S negates the quaternion's y and z.
# The real SH basis functions of degrees 1-3 (3DGS order) change sign by the parity of y and z
# in them: degree 1 (y, z, x); 2 (xy, yz, 3z^2-1, xz, x^2-y^2); 3 (y(3x^2-y^2), xyz,
# y(5z^2-1), z(5z^2-3), x(5z^2-1), z(x^2-y^2), x(x^2-3y^2)).
FLIP_XYZ = np.array([1.0, -1.0, -1.0])
FLIP_QUAT = np.array([1.0, 1.0, -1.0, -1.0])
FLIP_SH = np.array([1.0, -1, -1, 1, -1, 1, 1, -1, 1, -1, 1, -1, -1, 1, -1, 1])  # DC, then degrees 1-3


def fractional_bits(positions: np.ndarray) -> int:
    """The most fractional bits (<= 12, SPZ's default) with every |x| inside 24 bits."""
    m = float(np.abs(positions).max()) if positions.size else 0.0
    if not math.isfinite(m):
        raise DshgsError("SPZ: non-finite Gaussian positions; the splats cannot be written")
    if m >= (1 << 23) - 1:
        raise DshgsError(f"SPZ: a position of magnitude {m:.3g} does not fit SPZ's 24-bit fixed point; "
                         "export without --format spz")
    return int(max(0, min(12, 23 - math.ceil(math.log2(m + 1.0)))))


def _u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


def _quantize_sh(x: np.ndarray, bits: int) -> np.ndarray:
    bucket = 1 << (8 - bits)
    q = np.round(x * 128.0 + 128.0)
    return np.clip(np.floor((q + bucket / 2) / bucket) * bucket, 0, 255).astype(np.uint8)


def encode(means: np.ndarray, log_scales: np.ndarray, quats_wxyz: np.ndarray,
           opacity_logits: np.ndarray, sh: np.ndarray) -> bytes:
    """SPZ bytes (gzipped) of N splats: means [N,3], log_scales [N,3], quats [N,4] (w, x, y,
    z, any norm), opacity logits [N], sh [N,K,3] (K = 1, 4, 9 or 16)."""
    n, k = means.shape[0], sh.shape[1]
    degree = {1: 0, 4: 1, 9: 2, 16: 3}.get(k)
    if degree is None:
        raise DshgsError(f"SPZ: {k} SH coefficients per colour; SPZ stores degree 0..3 (1, 4, 9 or 16)")
    means, quats_wxyz = means * FLIP_XYZ, quats_wxyz * FLIP_QUAT  # RDF -> RUB
    sh = sh * FLIP_SH[:k, None]
    fb = fractional_bits(means)
    fixed = np.round(means.astype(np.float64) * (1 << fb)).astype(np.int64).reshape(-1)
    pos = np.stack([(fixed >> s) & 0xFF for s in (0, 8, 16)], -1).astype(np.uint8)
    q = quats_wxyz.astype(np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    q = np.where(q[:, :1] < 0, -q, q)
    rot = _u8(q[:, 1:] * 127.5 + 127.5)
    alpha = _u8(255.0 / (1.0 + np.exp(-opacity_logits.astype(np.float64))))
    colors = _u8(sh[:, 0, :] * (COLOR_SCALE * 255.0) + 127.5)
    scales = _u8((log_scales + 10.0) * 16.0)
    rest = sh[:, 1:, :].reshape(n, (k - 1) * 3).astype(np.float64)
    shq = np.concatenate([_quantize_sh(rest[:, :9], SH1_BITS),
                          _quantize_sh(rest[:, 9:], SH_REST_BITS)], 1) if k > 1 else rest.astype(np.uint8)
    raw = HEADER.pack(MAGIC, VERSION, n, degree, fb, 0, 0) + b"".join(
        a.tobytes() for a in (pos, alpha, colors, scales, rot, shq))
    return gzip.compress(raw, compresslevel=9, mtime=0)


def decode(data: bytes, name: str = "SPZ") -> dict[str, np.ndarray]:
    """The splats of SPZ bytes (versions 2): means [N,3], log_scales [N,3], quats [N,4]
    (wxyz, unit), opacity_logits [N], sh [N,K,3] float32. `name` is for errors."""
    try:
        raw = gzip.decompress(data)
    except (OSError, EOFError) as e:
        raise DshgsError(f"{name}: not a gzip stream ({e}); is it an .spz file?") from None
    if len(raw) < HEADER.size:
        raise DshgsError(f"{name}: shorter than the SPZ header; the file is truncated")
    magic, version, n, degree, fb, _flags, _ = HEADER.unpack_from(raw)
    if magic != MAGIC or version != VERSION or degree > 3:
        raise DshgsError(f"{name}: not an SPZ version {VERSION} file (magic {magic:#x}, version "
                         f"{version}, SH degree {degree}); rewrite it with `dshgs export --format spz`")
    k = (degree + 1) ** 2
    sizes = [n * 9, n, n * 3, n * 3, n * 3, n * (k - 1) * 3]
    if HEADER.size + sum(sizes) != len(raw):
        raise DshgsError(f"{name}: {len(raw)} bytes, the header says {HEADER.size + sum(sizes)}; "
                         "the file is truncated or corrupt")
    blocks, off = [], HEADER.size
    for s in sizes:
        blocks.append(np.frombuffer(raw, np.uint8, s, off))
        off += s
    pos, alpha, colors, scales, rot, shq = blocks
    p = pos.reshape(-1, 3).astype(np.int32)
    fixed = p[:, 0] | (p[:, 1] << 8) | (p[:, 2] << 16)
    fixed = np.where(fixed & 0x800000, fixed - (1 << 24), fixed)
    xyz = rot.reshape(n, 3) / 127.5 - 1.0
    w = np.sqrt(np.maximum(0.0, 1.0 - (xyz * xyz).sum(1)))
    a = np.clip(alpha / 255.0, 1e-6, 1 - 1e-6)
    sh = np.concatenate([(((colors.reshape(n, 1, 3) / 255.0) - 0.5) / COLOR_SCALE),
                         ((shq.reshape(n, k - 1, 3) - 128.0) / 128.0)], 1)
    return {"means": (fixed.reshape(n, 3) / (1 << fb) * FLIP_XYZ).astype(np.float32),  # RUB -> RDF
            "log_scales": (scales.reshape(n, 3) / 16.0 - 10.0).astype(np.float32),
            "quats": (np.concatenate([w[:, None], xyz], 1) * FLIP_QUAT).astype(np.float32),
            "opacity_logits": np.log(a / (1 - a)).astype(np.float32),
            "sh": (sh * FLIP_SH[:k, None]).astype(np.float32)}


def write_spz(path: Path, layer) -> int:
    """`layer` (a StaticLayer, world units) as an SPZ file at `path` (atomic); returns its size."""
    data = encode(*(t.detach().cpu().numpy() for t in (layer.means, layer.log_scales, layer.quats,
                                                        layer.opacity_logits, layer.sh)))
    with io.atomic_write(Path(path)) as tmp:
        Path(tmp).write_bytes(data)
    return len(data)


def read_spz(path: Path) -> dict[str, np.ndarray]:
    """The splats of the SPZ file `path` (see `decode`)."""
    path = Path(path)
    if not path.is_file():
        raise DshgsError(f"{path}: no such SPZ file")
    return decode(path.read_bytes(), str(path))
