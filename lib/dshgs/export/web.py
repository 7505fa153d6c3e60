"""`dshgs export NAME --out DIR --web WEBDIR`: a self-contained 4D viewer folder.

    write_web(export_dir, web_dir) -> {"bytes": ..., "static": N, "dynamic": M}

WEBDIR/index.html + viewer.js (package data, `export/web/`, a WebGL2 splat renderer) +
scene.js (the data, `window.DSHGS_SCENE = {...}`). Classic scripts and base64 data only:
chromium blocks module scripts and fetch() on file://, so the folder opens by a double
click, uploads as-is to any static host and needs no network.

scene.js carries the input cameras (the export's cameras.json; an unregistered frame's
interpolated pose, marked), the static layer as an SPZ file (`spz.py`) and the dynamic
layer as 4D Gaussians prepared for slicing at any t in the viewer (`dynamic_fields`):
the mean at mu_t, mu_t, the velocity Sigma_xyz,t / Sigma_tt, the time-independent
conditional covariance Sigma|t (log-scales + quaternion), the temporal std |l_t|, the
opacity and the 4D SH, quantised (u16 positions and times, f16 velocities, SPZ's u8
encodings for the rest) and gzipped. The viewer evaluates mu|t, p(t) (culled below
0.05), the SH at t towards the camera, and composites the static layer then the dynamic
one over it (stage 06's Eq. 7).
"""
from __future__ import annotations

import gzip
import json
import math
import shutil
from importlib import resources
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from .. import io
from ..errors import DshgsError
from ..gaussians4d import slicing
from ..gaussians4d.model import Gaussians4D
from . import spz
from ..gaussians4d.static_layer import StaticLayer
from ..raster.projection import covariance_from_quat_scale
from .splats import covariance_to_quat_scale, read_ply_layer

ASSETS = ("index.html", "viewer.js")
SCENE_FORMAT = 1


# positions, times and velocities are u16 planes of as few bits as keep the position error
# below 1/16 of the median dynamic Gaussian's smallest std (`_bits`), between these bounds
MIN_BITS, MAX_BITS = 8, 16
SH_BITS = 4  # the SH beyond DC: SPZ's bits for its higher degrees
ESCAPES = {0: "\\x00", 10: "\\n", 13: "\\r", 34: '\\"', 92: "\\\\"}
ASCII7 = [ESCAPES.get(v, chr(v)) for v in range(128)]


def ascii7(data: bytes) -> str:
    """`data` as the body of a JS string literal of 7-bit characters (7 bits of data each,
    MSB first, zero-padded; NUL, LF, CR, \" and \\ escaped): 1.2x its size where base64
    is 1.33x, and pure ASCII, so no charset a host declares can change it."""
    bits = np.unpackbits(np.frombuffer(data, np.uint8))
    bits = np.concatenate([bits, np.zeros(-len(bits) % 7, np.uint8)]).reshape(-1, 7)
    values = bits @ (1 << np.arange(6, -1, -1))
    return "".join(ASCII7[v] for v in values.tolist())


def morton_order(xyz: np.ndarray) -> np.ndarray:
    """Indices sorting points [N,3] along a Z-order curve (10 bits per axis): neighbours in
    space become neighbours in the file, which gzip (and the delta planes) exploit."""
    if len(xyz) == 0:
        return np.zeros(0, np.int64)
    lo, hi = xyz.min(0), xyz.max(0)
    q = np.clip((xyz - lo) / np.maximum(hi - lo, 1e-12) * 1023, 0, 1023).astype(np.int64)
    code = np.zeros(len(xyz), np.int64)
    for b in range(10):
        for a in range(3):
            code |= ((q[:, a] >> b) & 1) << (3 * b + a)
    return np.argsort(code, kind="stable")


def _linear_u(x: np.ndarray, bits: int) -> tuple[np.ndarray, float, float]:
    """x quantised to unsigned `bits` over its own range: (q, scale, offset), x ~ q*scale+offset."""
    lo, hi = (float(x.min()), float(x.max())) if x.size else (0.0, 0.0)
    top = (1 << bits) - 1
    scale = (hi - lo) / top if hi > lo else 1.0
    q = np.clip(np.round((x - lo) / scale), 0, top)
    return q.astype(np.uint16 if bits > 8 else np.uint8), scale, lo


def _bits(values: np.ndarray, step: float) -> int:
    """Bits for a linear quantisation of `values` with a step of at most `step`."""
    extent = float(values.max() - values.min()) if values.size else 0.0
    need = math.ceil(math.log2(extent / max(step, 1e-12) + 1.0)) if extent > 0 else MIN_BITS
    return int(min(max(need, MIN_BITS), MAX_BITS))


def _field(name: str, q: np.ndarray, scale: float = 1.0, offset: float = 0.0) -> tuple[dict, bytes]:
    """One field as planes (all of component 0, then 1, ...; a u16 plane as its low bytes,
    then its high bytes), each stored as it is or as differences from the previous value
    (mod 2^16 or 2^8), whichever gzips smaller."""
    kind = {np.dtype(np.uint8): "u8", np.dtype(np.uint16): "u16"}[q.dtype]
    planes = np.ascontiguousarray(q.reshape(q.shape[0], -1).T)
    delta = np.diff(planes, axis=1, prepend=np.zeros((planes.shape[0], 1), q.dtype))  # wraps (unsigned)

    def split(a: np.ndarray) -> bytes:
        b = a.astype(a.dtype.newbyteorder("<")).view(np.uint8).reshape(a.shape[0], a.shape[1], -1)
        return np.ascontiguousarray(b.transpose(0, 2, 1)).tobytes()
    use_delta = bool(planes.size) and len(gzip.compress(split(delta), 6)) < len(gzip.compress(split(planes), 6))
    data = split(delta if use_delta else planes)
    return ({"name": name, "type": kind, "dim": int(planes.shape[0]), "scale": scale, "offset": offset,
             "delta": use_delta}, data)


def dynamic_fields(model: Gaussians4D) -> tuple[list[dict], bytes, int]:
    """The dynamic layer as (field descriptors, gzipped planes, count); value = q * scale + offset
    (f16: the value itself). Only 4D Gaussians that can show in [0, 1] are kept: opacity
    x max p(t) over the clip >= 1/255 (the rasteriser's cut) and max p(t) >= 0.05."""
    p = {k: v.detach().double() for k, v in model.params.items()}
    L = slicing.scale_rotation_4d(p["log_scales"], p["q_left"], p["q_right"])
    std_t = torch.sqrt((L[:, 3, :] ** 2).sum(-1).clamp_min(slicing.MIN_TIME_STD ** 2))
    mu_t = p["times"]
    dt = mu_t.clamp(0, 1) - mu_t
    peak = torch.exp(-0.5 * (dt / std_t) ** 2)
    op = torch.sigmoid(p["opacity_logits"])
    keep = (peak >= slicing.CULL_THRESHOLD) & (op * peak >= 1.0 / 255)
    idx = torch.nonzero(keep).flatten()
    idx = idx[torch.from_numpy(morton_order(p["means"][idx].numpy()))]
    mean, cov, _ = slicing.slice_at(torch.cat([p["means"], mu_t[:, None]], 1)[idx], p["log_scales"][idx],
                                    p["q_left"][idx], p["q_right"][idx], mu_t[idx])
    vel = slicing.velocity(p["log_scales"][idx], p["q_left"][idx], p["q_right"][idx])
    quats, log_scales = covariance_to_quat_scale(cov)
    q = quats.double().numpy()
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    q = np.where(q[:, :1] < 0, -q, q)
    sh = p["sh"][idx].numpy()  # [M, K*(T+1), 3]
    u8 = lambda x: np.clip(np.round(x), 0, 255).astype(np.uint8)  # noqa: E731
    # the tolerances (`_bits`): a position step of tol; a velocity step moving the mean by at
    # most tol over the visible window (|t - mu_t| <= 2.45 std_t, p(t) >= 0.05); a time step
    # moving it by at most tol at the median speed and changing p(t) by < 1/8 of a std_t
    tol = float(np.median(log_scales.double().exp().min(1).values.numpy())) / 8 if len(idx) else 1.0
    window = 2.45 * float(np.median(std_t[idx].numpy())) if len(idx) else 1.0
    speed = float(np.median(vel.norm(dim=1).numpy())) if len(idx) else 1.0
    t_step = min(tol / max(speed, 1e-12), window / 2.45 / 8)
    pos_q = [_linear_u(mean[:, i].numpy(), _bits(mean[:, i].numpy(), tol)) for i in range(3)]
    t_q, t_s, t_o = _linear_u(mu_t[idx].numpy(), _bits(mu_t[idx].numpy(), t_step))
    k = sh.shape[1] // (model.time_degree + 1)
    dc = np.zeros(sh.shape[1], bool)
    dc[::k] = True  # the DC coefficient of each time band: SPZ's colour encoding
    c = spz.COLOR_SCALE * 255.0
    parts = [_field(f"pos{i}", qi, s, o) for i, (qi, s, o) in enumerate(pos_q)]
    parts += [_field("mu_t", t_q, t_s, t_o),
              *(_field(f"vel{i}", *_linear_u(vel[:, i].numpy(), _bits(vel[:, i].numpy(), tol / window)))
                for i in range(3)),
              _field("log_scale", u8((log_scales.double().numpy() + 10.0) * 16.0), 1 / 16, -10.0),
              _field("quat_xyz", u8(q[:, 1:] * 127.5 + 127.5), 1 / 127.5, -1.0),
              _field("log_std_t", u8((std_t[idx].log().numpy() + 10.0) * 16.0), 1 / 16, -10.0),
              _field("opacity", u8(op[idx].numpy() * 255.0), 1 / 255, 0.0),
              _field("sh_dc", u8(sh[:, dc, :] * c + 127.5), 1 / c, -127.5 / c)]
    if (~dc).any():
        parts.append(_field("sh_rest", spz._quantize_sh(sh[:, ~dc, :], SH_BITS), 1 / 128, -1.0))
    fields = [f for f, _ in parts]
    return fields, gzip.compress(b"".join(b for _, b in parts), compresslevel=9, mtime=0), len(idx)


def rigid_fields(rigid) -> tuple[dict, bytes]:
    """The rigid movers (gaussians4d/rigid.py, world units) for the viewer: one gzipped float32
    block, per object and frame a pose (w, x, y, z, tx, ty, tz, present), then per Gaussian
    its object, mean, covariance (xx, xy, xz, yy, yz, zz) and opacity, its SH [K,3] and its
    DC's time terms [T,3], all in the object's frame: the viewer poses them at t as
    RigidLayer.at_time does (slerp between frames, band 1 rotated as a vector)."""
    P = rigid.pose_matrices().double().numpy()                         # [O,F,4,4]
    O, F = P.shape[:2]
    q = Rotation.from_matrix(P[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(O, F, 4)  # xyzw
    poses = np.concatenate([q[..., 3:], q[..., :3], P[..., :3, 3], rigid.present.numpy()[..., None]], -1)
    p = {k: v.detach().double() for k, v in rigid.params.items()}
    cov = covariance_from_quat_scale(p["quats"], p["log_scales"].exp())
    six = torch.stack([cov[:, 0, 0], cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 1], cov[:, 1, 2], cov[:, 2, 2]], 1)
    rows = torch.cat([rigid.object.double()[:, None], p["means"], six, torch.sigmoid(p["opacity_logits"])[:, None],
                      p["sh"].reshape(len(rigid), -1), p["dc_time"].reshape(len(rigid), -1)], 1)
    data = np.concatenate([poses.reshape(-1), rows.numpy().reshape(-1)]).astype("<f4").tobytes()
    info = {"n": len(rigid), "n_objects": O, "n_frames": F, "K": int(p["sh"].shape[1]), "T": rigid.time_degree}
    return info, gzip.compress(data, compresslevel=9, mtime=0)


def _cameras(cams: dict) -> list[dict]:
    out = []
    for i, f in enumerate(cams.get("frames") or []):
        w2c = f.get("world_to_camera")
        guess = w2c is None and f.get("interpolated_world_to_camera") is not None
        w2c = f.get("interpolated_world_to_camera") if guess else w2c
        if w2c is None:
            continue
        out.append({"frame": i, "name": Path(f.get("file", f"{i:05d}.png")).stem,
                    "K": f.get("K", cams["K"]), "w2c": w2c, "interpolated": guess})
    return out


def scene_dict(export_dir: Path) -> tuple[dict, int, int]:
    """(the scene.js object, static count, dynamic count) of an export folder."""
    d = Path(export_dir)
    for need in ("static.ply", "cameras.json"):
        if not (d / need).is_file():
            raise DshgsError(f"{d / need}: missing; --web needs an export with the static layer and "
                             "cameras (run the pipeline through 05_static, then export again)")
    cams = io.read_json(d / "cameras.json")
    static = read_ply_layer(d / "static.ply")
    order = torch.from_numpy(morton_order(static.means.numpy()))
    static = StaticLayer(*(t[order] for t in (static.means, static.log_scales, static.quats,
                                              static.opacity_logits, static.sh)))
    scene = {"format": SCENE_FORMAT, "width": int(cams["width"]), "height": int(cams["height"]),
             "fps": float(cams.get("fps") or 10.0), "cameras": _cameras(cams),
             "static_spz": _blob(spz.encode(*(t.numpy() for t in (
                 static.means, static.log_scales, static.quats, static.opacity_logits, static.sh)))),
             "dynamic": None}
    if not scene["cameras"]:
        raise DshgsError(f"{d / 'cameras.json'}: no frame has a pose; the viewer needs at least one camera")
    n_dyn = 0
    if (d / "dynamic.npz").is_file():
        with np.load(d / "dynamic.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        if str(arrays.get("coords", "")) != "world":
            raise DshgsError(f"{d / 'dynamic.npz'}: not the documented world-unit file (format 2, coords "
                             "'world'); --web reads what `dshgs export` writes from 06's documented dynamic.npz")
        model = Gaussians4D.from_npz(arrays)
        fields, blob, n_dyn = dynamic_fields(model)
        scene["dynamic"] = {"n": n_dyn, "sh_degree": model.sh_degree, "time_degree": model.time_degree,
                            "time_period": model.time_period, "cull": slicing.CULL_THRESHOLD,
                            "n_frames": int(arrays.get("n_frames", len(scene["cameras"]))),
                            "fields": fields, "data": _blob(blob)}
        if model.rigid is not None and len(model.rigid):
            info, blob = rigid_fields(model.rigid)
            scene["rigid"] = {**info, "data": _blob(blob)}
            n_dyn += info["n"]
    return scene, len(static), n_dyn


def scene_js(scene: dict) -> str:
    """window.DSHGS_SCENE = {...}; with each blob's ascii7 string written raw (json.dumps
    would spell control characters as 6-character \\u escapes)."""
    blobs = []

    def lift(v):
        if isinstance(v, dict) and "ascii7" in v:
            blobs.append(v["ascii7"])
            return {"bytes": v["bytes"], "ascii7": f"@@BLOB{len(blobs) - 1}@@"}
        return {k: lift(x) for k, x in v.items()} if isinstance(v, dict) else v
    text = json.dumps(lift(scene), separators=(",", ":"))
    for i, b in enumerate(blobs):
        text = text.replace(f'"@@BLOB{i}@@"', '"' + b + '"', 1)
    return "window.DSHGS_SCENE = " + text + ";\n"


def _blob(data: bytes) -> dict:
    return {"bytes": len(data), "ascii7": ascii7(data)}


def asset_dir() -> Path:
    return Path(str(resources.files("dshgs.export") / "web"))


def write_web(export_dir: Path, web_dir: Path) -> dict:
    """Write the viewer folder `web_dir` (index.html, viewer.js, scene.js) from the export
    folder `export_dir`; returns {"bytes", "static", "dynamic"}."""
    web_dir = Path(web_dir)
    if web_dir.exists() and not web_dir.is_dir():
        raise DshgsError(f"--web {web_dir}: exists and is not a folder; pass a folder path")
    scene, n_static, n_dyn = scene_dict(export_dir)
    web_dir.mkdir(parents=True, exist_ok=True)
    for name in ASSETS:
        shutil.copyfile(asset_dir() / name, web_dir / name)
    with io.atomic_write(web_dir / "scene.js") as tmp:
        Path(tmp).write_text(scene_js(scene), encoding="ascii")
    size = sum(f.stat().st_size for f in web_dir.iterdir() if f.is_file())
    return {"bytes": size, "static": n_static, "dynamic": n_dyn}
