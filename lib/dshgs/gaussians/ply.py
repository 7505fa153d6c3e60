"""PLY export/import in the standard 3DGS layout (what SIBR, SuperSplat, antimatter15's
splat viewer and nerfstudio read):

    x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 f_rest_0 .. f_rest_{3(K-1)-1} opacity
    scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3

binary little endian, every property float32, one vertex per Gaussian. Values are raw
(pre-activation) as 3DGS stores them: opacity is a logit, scales are logs, rot is the
(w,x,y,z) quaternion as trained, normals are 0. f_rest is channel-major, as 3DGS's
`_features_rest.transpose(1, 2).flatten(1)`: all R coefficients (bands 1..), then G, then
B. Written and read with numpy alone.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from ..errors import DshgsError
from .model import GaussianModel
from ..raster.sh import degree_from_bases


def property_names(n_rest: int) -> list[str]:
    """Field names in file order for `n_rest` f_rest values (= 3 (K - 1))."""
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(n_rest)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def save_ply(path: str | Path, model: GaussianModel) -> Path:
    """Write `model` to `path` (parent folders created). Returns the path."""
    p = {k: v.detach().cpu().float().numpy() for k, v in model.params.items()}
    n = p["means"].shape[0]
    rest = p["shN"].transpose(0, 2, 1).reshape(n, -1)  # [N,3,K-1] -> channel-major
    cols = [p["means"], np.zeros((n, 3), np.float32), p["sh0"].reshape(n, 3), rest,
            p["opacities"].reshape(n, 1), p["scales"], p["quats"]]
    data = np.ascontiguousarray(np.concatenate(cols, 1), dtype="<f4")
    names = property_names(rest.shape[1])
    assert data.shape[1] == len(names)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {name}" for name in names]
    header += ["end_header"]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(data.tobytes())
    return path


_NP_TYPES = {"float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
             "uchar": "u1", "uint8": "u1", "char": "i1", "int8": "i1", "short": "i2",
             "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
             "uint": "u4", "uint32": "u4"}


_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


def read_header(f) -> tuple[str, int, list[tuple[str, str]]]:
    """(format, vertex count, [(name, numpy type)]) from an open binary file."""
    if f.readline(16).strip() != b"ply":
        raise DshgsError(f"{f.name}: not a PLY file (no 'ply' magic); export a 3DGS PLY")
    fmt, count, props, in_vertex = None, 0, [], False
    for _ in range(100_000):  # a header is a few dozen lines: more is not a PLY header
        line = f.readline(1024)
        if not line:
            raise DshgsError(f"{f.name}: PLY header has no end_header; the file is truncated, re-export it")
        tok = line.decode("ascii", "replace").split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "end_header":
            break
        if len(tok) < 2 or (tok[0] == "element" and len(tok) < 3) or (tok[0] == "property" and len(tok) < 3):
            raise DshgsError(f"{f.name}: malformed PLY header line {line[:60]!r}; re-export it")
        if tok[0] == "format":
            fmt = tok[1]
            if fmt not in _FORMATS:
                raise DshgsError(f"{f.name}: unknown PLY format {fmt[:40]!r}; re-export it as "
                                 "binary_little_endian")
        elif tok[0] == "element":
            in_vertex = tok[1] == "vertex"
            if in_vertex:
                try:
                    count = int(tok[2])
                except ValueError:
                    count = -1
                if count < 0:
                    raise DshgsError(f"{f.name}: vertex count {tok[2][:20]!r} is not a count; re-export it")
            elif props:
                raise DshgsError(f"{f.name}: elements after 'vertex' are not supported; "
                                 f"re-export with only the vertex element")
        elif tok[0] == "property" and in_vertex:
            if tok[1] == "list":
                raise DshgsError(f"{f.name}: list properties are not 3DGS PLY; re-export")
            if tok[1] not in _NP_TYPES:
                raise DshgsError(f"{f.name}: unknown PLY property type {tok[1][:20]!r}; re-export it")
            props.append((tok[2], _NP_TYPES[tok[1]]))
    else:
        raise DshgsError(f"{f.name}: PLY header has no end_header; re-export it")
    if fmt is None:
        raise DshgsError(f"{f.name}: PLY header has no format line; re-export it")
    if len({p for p, _ in props}) != len(props):
        raise DshgsError(f"{f.name}: a PLY property is declared twice; re-export it")
    return fmt, count, props


def load_ply(path: str | Path) -> GaussianModel:
    """Read a 3DGS PLY (any property order; binary little/big endian or ascii)."""
    path = Path(path)
    if not path.is_file():
        raise DshgsError(f"{path}: no such PLY file (or not a regular file); fix the path")
    with open(path, "rb") as f:
        fmt, n, props = read_header(f)
        names = [p for p, _ in props]
        if fmt == "ascii":
            try:
                arr = np.loadtxt(f, dtype=np.float64, max_rows=n, ndmin=2)
            except ValueError as e:
                raise DshgsError(f"{path}: ascii PLY data is not numbers ({str(e)[:80]}); re-export it") from None
            if arr.shape != (n, len(names)) and not (n == 0 and arr.size == 0):
                raise DshgsError(f"{path}: ascii PLY holds {arr.shape[0]}x{arr.shape[1] if arr.ndim > 1 else 0} "
                                 f"values, the header declares {n}x{len(names)}; re-export it")
            rec = {name: arr[:, i] for i, name in enumerate(names)}
        else:
            end = "<" if fmt == "binary_little_endian" else ">"
            dt = np.dtype([(p, end + t) for p, t in props])
            left = os.fstat(f.fileno()).st_size - f.tell()
            if n * dt.itemsize > left:
                raise DshgsError(f"{path}: the header declares {n} vertices ({n * dt.itemsize} bytes) but "
                                 f"{left} bytes follow; the file is truncated, re-export it")
            raw = np.frombuffer(f.read(n * dt.itemsize), dtype=dt, count=n)
            rec = {name: raw[name] for name in names}
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
            "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [k for k in need if k not in rec]
    if missing:
        raise DshgsError(f"{path}: missing 3DGS properties {missing}; re-export it as a 3DGS PLY")
    n_rest = len([k for k in names if k.startswith("f_rest_")])
    rest_names = {f"f_rest_{i}" for i in range(n_rest)}
    try:
        if n_rest % 3 or not rest_names <= set(names):
            raise ValueError(f"{n_rest} f_rest values, not f_rest_0..f_rest_(3k-1)")
        degree = degree_from_bases(n_rest // 3 + 1)
    except ValueError as e:
        raise DshgsError(f"{path}: {e}; re-export it as a 3DGS PLY") from None
    bad = [k for k in need if not np.all(np.isfinite(rec[k]))]
    if bad or not all(np.all(np.isfinite(rec[k])) for k in rest_names):
        raise DshgsError(f"{path}: property {(bad or ['f_rest'])[0]} holds NaN/Inf; re-create it from finite data")

    def col(*keys):
        return torch.from_numpy(np.stack([np.asarray(rec[k], np.float32) for k in keys], 1))

    rest = col(*[f"f_rest_{i}" for i in range(n_rest)]) if n_rest else torch.zeros(n, 0)
    params = {
        "means": col("x", "y", "z"),
        "quats": col("rot_0", "rot_1", "rot_2", "rot_3"),
        "scales": col("scale_0", "scale_1", "scale_2"),
        "opacities": col("opacity")[:, 0],
        "sh0": col("f_dc_0", "f_dc_1", "f_dc_2")[:, None, :],
        "shN": rest.reshape(n, 3, n_rest // 3).transpose(1, 2).contiguous(),
    }
    return GaussianModel(params, degree)
