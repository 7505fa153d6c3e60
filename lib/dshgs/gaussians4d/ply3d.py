"""Minimal reader/writer of the standard 3D Gaussian splatting PLY (binary little endian).

Fields, in the order of the 3DGS reference (`GaussianModel.save_ply`): x y z nx ny nz
f_dc_0..2 f_rest_0..f_rest_{3(K-1)-1} opacity scale_0..2 rot_0..3, all float32. Stored
values are the raw parameters: opacity logit, log scales, quaternion wxyz (any norm);
f_rest is channel-major (all R coefficients of degree >= 1, then G, then B).

Used by stage 06 for the frozen static model and for the demoted Gaussians; kept here
(rather than in dshgs.gaussians) so stage 06 does not wait on the core's PLY module.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import io
from ..errors import DshgsError

_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
          "uchar": "u1", "uint8": "u1", "char": "i1", "int8": "i1", "short": "<i2",
          "int16": "<i2", "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4",
          "uint": "<u4", "uint32": "<u4"}


def read_ply(path: Path) -> dict[str, np.ndarray]:
    """{"means" [N,3], "log_scales" [N,3], "quats" [N,4] (wxyz), "opacity_logits" [N],
    "sh" [N,K,3]} float32 from a 3DGS PLY."""
    path = Path(path)
    if not path.is_file():
        raise DshgsError(f"{path}: no such PLY; re-run 05_static")
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise DshgsError(f"{path}: not a PLY file (no 'ply' ... 'end_header'); re-run 05_static")
    header = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise DshgsError(f"{path}: only binary_little_endian PLYs are read; re-export it")
    n, props, in_vertex = 0, [], False
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n, in_vertex = int(parts[2]), True
        elif parts[:1] == ["element"]:
            in_vertex = False
        elif parts[:1] == ["property"] and in_vertex:
            if parts[1] == "list" or parts[1] not in _TYPES:
                raise DshgsError(f"{path}: unsupported vertex property {line!r}; re-export it")
            props.append((parts[2], _TYPES[parts[1]]))
    dtype = np.dtype(props)
    body = data[end + len(b"end_header\n"):]
    if len(body) < n * dtype.itemsize:
        raise DshgsError(f"{path}: truncated ({len(body)} bytes for {n} vertices); re-run 05_static")
    v = np.frombuffer(body, dtype=dtype, count=n)
    names = set(dtype.names or ())
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
            "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [k for k in need if k not in names]
    if missing:
        raise DshgsError(f"{path}: missing 3DGS fields {missing}; it is not a 3DGS PLY")
    rest = sorted((k for k in names if k.startswith("f_rest_")), key=lambda k: int(k[7:]))
    k_rest = len(rest) // 3
    if len(rest) % 3 or int(round((k_rest + 1) ** 0.5)) ** 2 != k_rest + 1:
        raise DshgsError(f"{path}: {len(rest)} f_rest fields is not 3((d+1)^2-1); re-export it")
    col = lambda *ks: np.stack([v[k].astype(np.float32) for k in ks], -1)  # noqa: E731
    dc = col("f_dc_0", "f_dc_1", "f_dc_2")[:, None, :]
    if k_rest:
        fr = col(*rest).reshape(n, 3, k_rest).transpose(0, 2, 1)
        sh = np.concatenate([dc, fr], 1)
    else:
        sh = dc
    return {"means": col("x", "y", "z"), "log_scales": col("scale_0", "scale_1", "scale_2"),
            "quats": col("rot_0", "rot_1", "rot_2", "rot_3"),
            "opacity_logits": v["opacity"].astype(np.float32), "sh": np.ascontiguousarray(sh)}


def write_ply(path: Path, means: np.ndarray, log_scales: np.ndarray, quats: np.ndarray,
              opacity_logits: np.ndarray, sh: np.ndarray) -> None:
    """Write a 3DGS PLY (atomically). sh [N,K,3]; the other arrays as in `read_ply`."""
    means = np.asarray(means, np.float32).reshape(-1, 3)
    n = means.shape[0]
    sh = np.asarray(sh, np.float32)
    k = sh.shape[1] if sh.ndim == 3 else sh.size // max(3 * n, 1)
    sh = sh.reshape(n, k, 3)
    rest = sh[:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * (k - 1))
    cols = [means, np.zeros((n, 3), np.float32), sh[:, 0, :], rest,
            np.asarray(opacity_logits, np.float32).reshape(n, 1),
            np.asarray(log_scales, np.float32).reshape(n, 3),
            np.asarray(quats, np.float32).reshape(n, 4)]
    names = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
             + [f"f_rest_{i}" for i in range(3 * (k - 1))]
             + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
    table = np.ascontiguousarray(np.concatenate(cols, 1), dtype="<f4")
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {n}\n"
              + "".join(f"property float {nm}\n" for nm in names)
              + "end_header\n").encode("ascii")
    with io.atomic_write(path) as tmp:
        Path(tmp).write_bytes(header + table.tobytes())
