"""The Gaussians of an export, in world units: what other 3DGS tools open.

    static.ply          05's static Gaussians merged with 06's demoted ones
                        (static_demoted.ply): the layer `background/` shows
    dynamic.npz         06's 4D Gaussians converted to world units (`dynamic_to_world`)
    sliced/00000.ply    (`--sliced`) one standard 3DGS PLY per frame: static.ply plus the
                        4D Gaussians sliced at that frame's time (`slice_to_3d`)

World units: x_world = x_norm / s + c for the normalisation (c, s) the Gaussian stages
trained in. A 3D Gaussian's log-scales shift by -log(s). A 4D Gaussian's covariance
Sigma [4,4] becomes D Sigma D with D = diag(1/s, 1/s, 1/s, 1) (time is not rescaled),
which is no longer R S S^T R^T for the same R, so it is factored again (eigh, float64)
into log-scales and the left/right quaternions of its rotation (`slicing.
quaternions_from_rotation_4d`). The conditional mean, covariance and p(t) at every t then
equal the normalised ones mapped to world units, and colours are unchanged (SH directions
and the time basis do not depend on the spatial scale).
"""
from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import torch

from .. import io
from ..gaussians4d import slicing
from ..gaussians4d.demote import rotmat_to_quat
from ..gaussians4d.model import Gaussians4D
from ..gaussians4d.render import slice_with_rigid
from ..gaussians4d.rigid import RigidLayer
from ..gaussians4d.static_layer import StaticLayer
from ..train.cameras import Normalization

log = logging.getLogger("dshgs.export")
IDENTITY = Normalization(np.zeros(3), 1.0)  # StaticLayer.write_ply of a layer already in world units
DYNAMIC_NPZ_FORMAT = 2  # 06 writes format 1 (normalised); the export's world-unit file is 2


def read_ply_layer(path: Path) -> StaticLayer:
    """A 3DGS PLY (any vertex count, 0 included) as a StaticLayer in the PLY's own units."""
    from ..gaussians.ply import load_ply, read_header

    with open(path, "rb") as f:
        _, n, props = read_header(f)
    if n == 0:
        n_rest = sum(1 for name, _ in props if name.startswith("f_rest_"))
        return StaticLayer.empty(int(round(math.sqrt(n_rest // 3 + 1))) - 1)
    return StaticLayer.from_gaussian_params(dict(load_ply(path).params.items()))


def merged_static(static_ply: Path, demoted_ply: Path | None) -> tuple[StaticLayer, int]:
    """(05's static.ply + 06's static_demoted.ply, number of demoted Gaussians), world units."""
    layer = read_ply_layer(static_ply)
    if demoted_ply is None or not Path(demoted_ply).is_file():
        return layer, 0
    demoted = read_ply_layer(demoted_ply)
    return (layer.cat(demoted) if len(demoted) else layer), len(demoted)


def write_layer_ply(path: Path, layer: StaticLayer) -> None:
    """A standard 3DGS PLY of a world-unit layer (atomic; a 0-vertex layer is a valid PLY)."""
    if len(layer) == 0:
        layer.write_ply(path, IDENTITY)
        return
    from ..gaussians.ply import save_ply

    with io.atomic_write(path) as tmp:
        save_ply(tmp, layer.to_gaussian_model())


def covariance_to_params_4d(cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(log_scales [N,4], q_left [N,4], q_right [N,4]) with R S S^T R^T = cov [N,4,4]."""
    evals, Q = torch.linalg.eigh(cov.double())
    Q[:, :, 0] *= torch.sign(torch.linalg.det(Q))[:, None]  # a proper rotation (SO(4))
    ql, qr = slicing.quaternions_from_rotation_4d(Q)
    return 0.5 * evals.clamp_min(1e-30).log(), ql, qr


def covariance_to_quat_scale(cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(quats [N,4] wxyz, log_scales [N,3]) with R diag(exp(2 log_scales)) R^T = cov [N,3,3]."""
    evals, evecs = torch.linalg.eigh(cov.double())
    evecs[:, :, 0] *= torch.sign(torch.linalg.det(evecs))[:, None]
    return rotmat_to_quat(evecs).float(), (0.5 * evals.clamp_min(1e-30).log()).float()


def dynamic_to_world(model: Gaussians4D, norm: Normalization) -> Gaussians4D:
    """The same 4D Gaussians with positions in world units (see the module docstring)."""
    p = {k: v.detach() for k, v in model.params.items()}
    n = len(model)
    out = {k: v.clone() for k, v in p.items()}
    if n:
        cov = slicing.covariance_4d(p["log_scales"].double(), p["q_left"].double(), p["q_right"].double())
        d = torch.tensor([1.0 / norm.scale] * 3 + [1.0], dtype=torch.float64)
        ls, ql, qr = covariance_to_params_4d(d[:, None] * cov * d[None, :])
        out.update(log_scales=ls.float(), q_left=ql.float(), q_right=qr.float(),
                   means=torch.from_numpy(norm.undo(p["means"].double().numpy())).float())
    world = Gaussians4D(out, model.sh_degree, model.time_degree, model.time_period)
    if model.rigid is not None:
        world.extra["rigid"] = model.rigid.transformed(-norm.center * norm.scale, 1.0 / norm.scale)
    return world


def world_npz(npz_path: Path, fps: float | None) -> dict | None:
    """The export's dynamic.npz arrays from 06's (normalised) one; None when 06's file is
    not in the documented format (it is then copied as it is)."""
    with np.load(npz_path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    need = {"means4d", "scales4d", "q_left", "q_right", "opacity", "sh", "norm_center", "norm_scale"}
    if not need <= set(d) or str(d.get("coords", "")) != "normalized":
        return None
    norm = Normalization(np.asarray(d["norm_center"], np.float64).reshape(3), float(d["norm_scale"]))
    world = dynamic_to_world(Gaussians4D.from_npz(d), norm)
    out = dict(d)
    out.update(world.to_npz())
    rigid = RigidLayer.from_npz(d, int(d.get("n_frames", 0)), world.sh_degree)
    out.update(rigid.transformed(-norm.center * norm.scale, 1.0 / norm.scale).to_npz())
    out.update({"format": np.int32(DYNAMIC_NPZ_FORMAT), "coords": np.array("world"),
                "fps": np.float32(fps or 0.0)})
    return out


def slice_to_3d(model: Gaussians4D, t: float) -> StaticLayer:
    """The 3D Gaussians `model` renders at normalised time t (p(t) >= the cull threshold),
    as a StaticLayer: opacity sigmoid x p(t), SH at time t, covariance factored."""
    with torch.no_grad():
        s = slice_with_rigid(model, t)
    if s["means"].shape[0] == 0:
        return StaticLayer.empty(model.sh_degree)
    quats, log_scales = covariance_to_quat_scale(s["covars"])
    op = s["opacities"].clamp(1e-6, 1 - 1e-6)
    return StaticLayer(s["means"].float(), log_scales, quats, torch.logit(op).float(),
                       s["sh"].float().contiguous())


def write_sliced(out_dir: Path, static: StaticLayer, dynamic: Gaussians4D | None, n_frames: int,
                 progress=None, fmt: str = "ply") -> int:
    """out_dir/00000.ply (fmt "spz": 00000.spz) ... one file per frame (static + dynamic at
    t = i / (F - 1)); returns the number written. World units in, world units out."""
    from .spz import write_spz

    write = {"ply": write_layer_ply, "spz": write_spz}[fmt]
    times = slicing.frame_times(n_frames).tolist()
    frames = range(n_frames)
    for i in (progress(frames, total=n_frames, desc=f"export sliced {fmt}") if progress else frames):
        layer = static if dynamic is None else static.cat(slice_to_3d(dynamic, times[i]))
        write(Path(out_dir) / f"{i:05d}.{fmt}", layer)
    return n_frames
