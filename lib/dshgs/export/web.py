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

import base64
import gzip
import json
import shutil
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from .. import io
from ..errors import DshgsError
from ..gaussians4d import slicing
from ..gaussians4d.model import Gaussians4D
from . import spz
from .splats import covariance_to_quat_scale, read_ply_layer

ASSETS = ("index.html", "viewer.js")
SCENE_FORMAT = 1


def _linear_u(x: np.ndarray, bits: int) -> tuple[np.ndarray, float, float]:
    """x quantised to unsigned `bits` over its own range: (q, scale, offset), x ~ q*scale+offset."""
    lo, hi = (float(x.min()), float(x.max())) if x.size else (0.0, 0.0)
    top = (1 << bits) - 1
    scale = (hi - lo) / top if hi > lo else 1.0
    q = np.clip(np.round((x - lo) / scale), 0, top)
    return q.astype(np.uint16 if bits > 8 else np.uint8), scale, lo


def _field(name: str, q: np.ndarray, scale: float = 1.0, offset: float = 0.0) -> tuple[dict, bytes]:
    kind = {np.dtype(np.uint8): "u8", np.dtype(np.uint16): "u16", np.dtype(np.float16): "f16"}[q.dtype]
    q = np.ascontiguousarray(q.reshape(q.shape[0], -1))
    # one plane per component (all x, then all y, ...): what gzip compresses best
    return ({"name": name, "type": kind, "dim": int(q.shape[1]), "scale": scale, "offset": offset},
            np.ascontiguousarray(q.T).astype(q.dtype.newbyteorder("<")).tobytes())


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
    mean, cov, _ = slicing.slice_at(torch.cat([p["means"], mu_t[:, None]], 1)[idx], p["log_scales"][idx],
                                    p["q_left"][idx], p["q_right"][idx], mu_t[idx])
    vel = slicing.velocity(p["log_scales"][idx], p["q_left"][idx], p["q_right"][idx])
    quats, log_scales = covariance_to_quat_scale(cov)
    q = quats.double().numpy()
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    q = np.where(q[:, :1] < 0, -q, q)
    sh = p["sh"][idx].numpy()  # [M, K*(T+1), 3]
    u8 = lambda x: np.clip(np.round(x), 0, 255).astype(np.uint8)  # noqa: E731
    pos_q = [_linear_u(mean[:, i].numpy(), 16) for i in range(3)]
    t_q, t_s, t_o = _linear_u(mu_t[idx].numpy(), 16)
    k = sh.shape[1] // (model.time_degree + 1)
    dc = np.zeros(sh.shape[1], bool)
    dc[::k] = True  # the DC coefficient of each time band: SPZ's colour encoding
    c = spz.COLOR_SCALE * 255.0
    parts = [_field(f"pos{i}", qi, s, o) for i, (qi, s, o) in enumerate(pos_q)]
    parts += [_field("mu_t", t_q, t_s, t_o),
              _field("vel", vel.numpy().astype(np.float16)),
              _field("log_scale", u8((log_scales.double().numpy() + 10.0) * 16.0), 1 / 16, -10.0),
              _field("quat_xyz", u8(q[:, 1:] * 127.5 + 127.5), 1 / 127.5, -1.0),
              _field("log_std_t", u8((std_t[idx].log().numpy() + 10.0) * 16.0), 1 / 16, -10.0),
              _field("opacity", u8(op[idx].numpy() * 255.0), 1 / 255, 0.0),
              _field("sh_dc", u8(sh[:, dc, :] * c + 127.5), 1 / c, -127.5 / c)]
    if (~dc).any():
        parts.append(_field("sh_rest", spz._quantize_sh(sh[:, ~dc, :], spz.SH1_BITS), 1 / 128, -1.0))
    fields = [f for f, _ in parts]
    return fields, gzip.compress(b"".join(b for _, b in parts), compresslevel=9, mtime=0), len(idx)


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
    scene = {"format": SCENE_FORMAT, "width": int(cams["width"]), "height": int(cams["height"]),
             "fps": float(cams.get("fps") or 10.0), "cameras": _cameras(cams),
             "static_spz": base64.b64encode(spz.encode(*(t.numpy() for t in (
                 static.means, static.log_scales, static.quats, static.opacity_logits, static.sh)))).decode(),
             "dynamic": None}
    if not scene["cameras"]:
        raise DshgsError(f"{d / 'cameras.json'}: no frame has a pose; the viewer needs at least one camera")
    n_dyn = 0
    if (d / "dynamic.npz").is_file():
        with np.load(d / "dynamic.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        if str(arrays.get("coords", "")) != "world":
            raise DshgsError(f"{d / 'dynamic.npz'}: not in world units (format 2); export it again with "
                             "`dshgs export`")
        model = Gaussians4D.from_npz(arrays)
        fields, blob, n_dyn = dynamic_fields(model)
        scene["dynamic"] = {"n": n_dyn, "sh_degree": model.sh_degree, "time_degree": model.time_degree,
                            "time_period": model.time_period, "cull": slicing.CULL_THRESHOLD,
                            "n_frames": int(arrays.get("n_frames", len(scene["cameras"]))),
                            "fields": fields, "data": base64.b64encode(blob).decode()}
    return scene, len(static), n_dyn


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
        Path(tmp).write_text("window.DSHGS_SCENE = " + json.dumps(scene, separators=(",", ":")) + ";\n")
    size = sum(f.stat().st_size for f in web_dir.iterdir() if f.is_file())
    return {"bytes": size, "static": n_static, "dynamic": n_dyn}
