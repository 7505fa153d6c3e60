"""Rigid movers: 3D Gaussians in each object's own frame, moved by one pose per frame.

What Street Gaussians (ECCV 2024) and OmniRe (ICLR 2025) do for vehicles, with the pose
track decided and fitted from the clip's own tracks (04's `rigid.json`, motion/rigidity.py)
instead of given boxes. A rigid object spends its Gaussians on its shape once, not on its
shape at every time (a 4D Gaussian per piece re-learns one motion everywhere).

Parameters (raw, as optimised; all in the normalised frame 05 and 06 train in):
    means          [N,3]   position in the object's frame
    log_scales     [N,3]   (exp) standard deviations
    quats          [N,4]   (normalised) wxyz rotation in the object's frame
    opacity_logits [N]     (sigmoid) opacity
    sh             [N,K,3] SH in the object's frame, degree <= 1 (why: below)
    dc_time        [N,T,3] the DC term's change in time: at t in [0, 1] (frame f of F at
                   f / (F - 1)) the DC is sh[:, 0] + sum_k dc_time[:, k-1] cos(pi k t), so
                   an object turning under a fixed light changes its shading while its shape
                   stays rigid (diffuse shading: the DC alone, 3 T numbers a Gaussian)
    pose_rot       [F,O,3] axis-angle correction w of object o's rotation at frame f
    pose_trans     [F,O,3] correction v of its translation (frame-major: a training step
                   updates the rows of the frames it saw, train/visible_adam.py)
Fixed: object [N] (each Gaussian's object, 0..O-1), base_rot [O,F,3,3] / base_trans [O,F,3]
(the fitted track), present [O,F] (frames the object is in view and posed).
Pose at frame f: R = exp(w) R0, T = T0 + v, so x_world = R x_object + T.

SH degree <= 1 because a posed Gaussian's colour must be the same whether a renderer turns
the view direction into the object's frame or reads world-frame coefficients: band 1 is
C1 g.d with g = (-c3, -c1, c2), a vector, and rotates exactly as g -> R g; higher bands need
Wigner matrices. `at_frame` hands out world-frame coefficients, so every renderer of 3D
Gaussians (the viewer, the sliced PLYs, the web export) shows a rigid object unchanged.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..raster.projection import quat_to_rotmat
from ..raster.sh import num_sh_bases
from ..train.pose_opt import axis_angle_to_matrix

GAUSS_PARAMS = ("means", "log_scales", "quats", "opacity_logits", "sh", "dc_time")
POSE_PARAMS = ("pose_rot", "pose_trans")
MAX_SH_DEGREE = 1


def rotate_sh_band1(sh: Tensor, R: Tensor) -> Tensor:
    """SH [N,K,3] (K = 1 or 4) of Gaussians in a frame rotated by R [N,3,3] into the outer
    frame: band 1's vector g = (-c3, -c1, c2) per channel goes to R g (exact)."""
    if sh.shape[1] == 1:
        return sh
    g = torch.stack([-sh[:, 3], -sh[:, 1], sh[:, 2]], 1)          # [N,3(xyz),3(rgb)]
    g = R @ g
    return torch.stack([sh[:, 0], -g[:, 1], g[:, 2], -g[:, 0]], 1)


@dataclass
class RigidLayer:
    params: dict[str, Tensor]
    object: Tensor          # [N] long
    object_ids: list[int]   # stage 01's instance id of each object
    base_rot: Tensor        # [O,F,3,3]
    base_trans: Tensor      # [O,F,3]
    present: Tensor         # [O,F] bool

    # -- construction ------------------------------------------------------------------
    @classmethod
    def empty(cls, n_frames: int, sh_degree: int = 1, time_degree: int = 0) -> "RigidLayer":
        k = num_sh_bases(min(sh_degree, MAX_SH_DEGREE))
        z = torch.zeros
        return cls({"means": z(0, 3), "log_scales": z(0, 3), "quats": z(0, 4), "opacity_logits": z(0),
                    "sh": z(0, k, 3), "dc_time": z(0, time_degree, 3), "pose_rot": z(n_frames, 0, 3),
                    "pose_trans": z(n_frames, 0, 3)},
                   torch.zeros(0, dtype=torch.long), [], z(0, n_frames, 3, 3), z(0, n_frames, 3),
                   torch.zeros(0, n_frames, dtype=torch.bool))

    @classmethod
    def from_points(cls, object_ids: list[int], object_to_world: Tensor, present: Tensor, xyz: Tensor,
                    obj: Tensor, rgb: Tensor, spacing: Tensor, opacity: float = 0.5,
                    sh_degree: int = 1, time_degree: int = 0) -> "RigidLayer":
        """One isotropic Gaussian per point: xyz [N,3] in its object's frame, obj [N] the
        object index, rgb [N,3] in [0,1], spacing [N] its std; object_to_world [O,F,4,4] the
        fitted track (any value where not present [O,F])."""
        from .sh4d import rgb_to_dc

        n, (O, F) = len(xyz), present.shape
        k = num_sh_bases(min(sh_degree, MAX_SH_DEGREE))
        sh = torch.zeros(n, k, 3)
        sh[:, 0] = rgb_to_dc(rgb.float())
        quats = torch.zeros(n, 4)
        quats[:, 0] = 1
        P = object_to_world.float()
        return cls({"means": xyz.float().clone(), "log_scales": spacing.float().clamp_min(1e-8).log()[:, None]
                    .expand(n, 3).clone(), "quats": quats, "sh": sh, "dc_time": torch.zeros(n, time_degree, 3),
                    "opacity_logits": torch.full((n,), math.log(opacity / (1 - opacity))),
                    "pose_rot": torch.zeros(F, O, 3), "pose_trans": torch.zeros(F, O, 3)},
                   obj.long().clone(), [int(i) for i in object_ids], P[..., :3, :3].clone(),
                   P[..., :3, 3].clone(), present.bool().clone())

    # -- views -------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.params["means"].shape[0])

    @property
    def n_objects(self) -> int:
        return len(self.object_ids)

    @property
    def n_frames(self) -> int:
        return int(self.present.shape[1])

    @property
    def device(self) -> torch.device:
        return self.params["means"].device

    def to(self, device) -> "RigidLayer":
        return RigidLayer({k: v.detach().to(device) for k, v in self.params.items()}, self.object.to(device),
                          list(self.object_ids), self.base_rot.to(device), self.base_trans.to(device),
                          self.present.to(device))

    @property
    def time_degree(self) -> int:
        return int(self.params["dc_time"].shape[1])

    def time_of(self, f: int) -> float:
        return f / max(self.n_frames - 1, 1)

    def requires_grad_(self, flag: bool = True) -> "RigidLayer":
        for k in GAUSS_PARAMS + POSE_PARAMS:
            self.params[k] = self.params[k].detach().requires_grad_(flag)
        return self

    def parameter_count(self) -> int:
        """Learned numbers: every Gaussian's and one 6-dof pose per object and frame."""
        return int(sum(self.params[k].numel() for k in GAUSS_PARAMS)
                   + 6 * int(self.present.sum()))

    def poses(self, f: int) -> tuple[Tensor, Tensor]:
        """(R [O,3,3], T [O,3]) object_to_world at frame f, corrections applied."""
        p = self.params
        R = axis_angle_to_matrix(p["pose_rot"][f]) @ self.base_rot[:, f]
        return R, self.base_trans[:, f] + p["pose_trans"][f]

    def pose_matrices(self) -> Tensor:
        """object_to_world [O,F,4,4] of every frame (no gradient)."""
        with torch.no_grad():
            p = self.params
            out = torch.zeros(self.n_objects, self.n_frames, 4, 4, device=self.device)
            out[..., :3, :3] = axis_angle_to_matrix(p["pose_rot"]).transpose(0, 1) @ self.base_rot
            out[..., :3, 3] = self.base_trans + p["pose_trans"].transpose(0, 1)
            out[..., 3, 3] = 1
        return out

    def at_frame(self, f: int) -> dict[str, Tensor]:
        """The 3D Gaussians of the objects present at frame f, posed in the world: means [M,3],
        covars [M,3,3], opacities [M], sh [M,K,3] (world frame), index [M] into this layer."""
        keep = self.present[self.object, f]
        index = torch.nonzero(keep).flatten()
        R, T = self.poses(f)
        return self._posed(index, R, T, self.time_of(f))

    def at_time(self, t: float) -> dict[str, Tensor]:
        """As at_frame at normalised time t = f / (F - 1); between frames the pose is
        interpolated (rotation along the geodesic, translation linearly), present where
        both neighbouring frames are."""
        F = self.n_frames
        x = min(max(float(t), 0.0), 1.0) * max(F - 1, 0)
        f0 = int(math.floor(x))
        f1, s = min(f0 + 1, F - 1), x - f0
        if s < 1e-6 or f1 == f0:
            return self.at_frame(f0)
        if s > 1 - 1e-6:
            return self.at_frame(f1)
        with torch.no_grad():
            R0, T0 = self.poses(f0)
            R1, T1 = self.poses(f1)
            R = torch.stack([_slerp(a, b, s) for a, b in zip(R0, R1)]) if len(R0) else R0
            T = (1 - s) * T0 + s * T1
            keep = self.present[self.object, f0] & self.present[self.object, f1]
            return self._posed(torch.nonzero(keep).flatten(), R, T, x / max(F - 1, 1))

    def _posed(self, index: Tensor, R: Tensor, T: Tensor, t: float) -> dict[str, Tensor]:
        p = self.params
        if len(index) == len(self):  # every object present (the usual case): no gathers, whose
            rows = lambda k: p[k]  # noqa: E731  backward scatters every row into zeros
            o = self.object
        else:
            rows = lambda k: p[k].index_select(0, index)  # noqa: E731
            o = self.object.index_select(0, index)
        Rn = R.index_select(0, o)
        means = (Rn @ rows("means")[..., None])[..., 0] + T.index_select(0, o)
        # Sigma = M M^T with M = R_pose R_q S (PSD by construction, as projection.py's)
        M = Rn @ (quat_to_rotmat(rows("quats")) * torch.exp(rows("log_scales"))[..., None, :])
        covars = M @ M.transpose(-1, -2)
        sh = rows("sh")
        if self.time_degree:
            k = torch.arange(1, self.time_degree + 1, dtype=sh.dtype, device=sh.device)
            dc = sh[:, :1] + (rows("dc_time") * torch.cos(math.pi * k * t)[:, None]).sum(1, keepdim=True)
            sh = torch.cat([dc, sh[:, 1:]], 1)
        return {"means": means, "covars": covars, "sh": rotate_sh_band1(sh, Rn), "index": index,
                "opacities": torch.sigmoid(rows("opacity_logits"))}

    def smoothness(self, f: int | None = None) -> Tensor:
        """Summed squared second differences of the pose corrections (rotation in rad,
        translation in normalised units) over the triples of consecutive present frames, all
        of them or (f given) those holding frame f: a track smoothed in time, as the issue
        asks, without pulling the fitted poses to a model of motion."""
        p = self.params
        F = self.n_frames
        centres = range(1, F - 1) if f is None else range(max(f - 1, 1), min(f + 1, F - 2) + 1)
        total = p["pose_rot"].sum() * 0
        for c in centres:
            ok = self.present[:, c - 1] & self.present[:, c] & self.present[:, c + 1]
            if not bool(ok.any()):
                continue
            for k in POSE_PARAMS:
                x = p[k]
                total = total + (x[c + 1] - 2 * x[c] + x[c - 1])[ok].pow(2).sum()
        return total

    def pose_rows(self, f: int) -> Tensor:
        """The frame rows [f-2, f+2] a step on frame f moves (its pose and its smoothness's)."""
        return torch.arange(max(f - 2, 0), min(f + 2, self.n_frames - 1) + 1, device=self.device)

    # -- editing -----------------------------------------------------------------------
    def rows(self) -> dict[str, Tensor]:
        """The per-Gaussian tensors (and the object index) for a densification strategy's
        row edits (gaussians/ops.py); `set_rows` takes the edited dict back."""
        return {**{k: self.params[k] for k in GAUSS_PARAMS}, "object": self.object}

    def set_rows(self, rows: dict[str, Tensor]) -> None:
        for k in GAUSS_PARAMS:
            self.params[k] = rows[k]
        self.object = rows["object"]

    def keep_rows(self, keep: Tensor) -> None:
        """Keep the Gaussians where keep [N] (no optimiser: after training)."""
        for k in GAUSS_PARAMS:
            self.params[k] = self.params[k].detach()[keep]
        self.object = self.object[keep]

    # -- serialisation -----------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"params": {k: v.detach().cpu().clone() for k, v in self.params.items()},
                "object": self.object.cpu().clone(), "object_ids": list(self.object_ids),
                "base_rot": self.base_rot.cpu().clone(), "base_trans": self.base_trans.cpu().clone(),
                "present": self.present.cpu().clone()}

    @classmethod
    def from_state_dict(cls, d: dict) -> "RigidLayer":
        return cls({k: v.float() for k, v in d["params"].items()}, d["object"].long(), list(d["object_ids"]),
                   d["base_rot"].float(), d["base_trans"].float(), d["present"].bool())

    def to_npz(self) -> dict[str, np.ndarray]:
        """dynamic.npz's rigid section (docs/formats.md): the final poses, corrections applied,
        and the Gaussians in object coordinates."""
        a = lambda x: x.detach().cpu().float().numpy()  # noqa: E731
        p = self.params
        return {"rigid_object_ids": np.asarray(self.object_ids, np.int64),
                "rigid_object_to_world": a(self.pose_matrices()), "rigid_present": self.present.cpu().numpy(),
                "rigid_object": self.object.cpu().numpy().astype(np.int32), "rigid_means": a(p["means"]),
                "rigid_scales": a(p["log_scales"]), "rigid_quats": a(p["quats"]),
                "rigid_opacity": a(p["opacity_logits"]), "rigid_sh": a(p["sh"]), "rigid_dc_time": a(p["dc_time"])}

    @classmethod
    def from_npz(cls, d: dict, n_frames: int, sh_degree: int = 1) -> "RigidLayer":
        """The rigid section of a dynamic.npz; an empty layer when the file has none (a file
        written before rigid movers, or a clip with none)."""
        if "rigid_means" not in d:
            return cls.empty(n_frames, sh_degree)
        f = lambda k: torch.from_numpy(np.ascontiguousarray(d[k], np.float32))  # noqa: E731
        P = f("rigid_object_to_world")
        O, F = P.shape[:2]
        return cls({"means": f("rigid_means").reshape(-1, 3), "log_scales": f("rigid_scales").reshape(-1, 3),
                    "quats": f("rigid_quats").reshape(-1, 4), "opacity_logits": f("rigid_opacity").reshape(-1),
                    "sh": f("rigid_sh"), "dc_time": f("rigid_dc_time"), "pose_rot": torch.zeros(F, O, 3),
                    "pose_trans": torch.zeros(F, O, 3)},
                   torch.from_numpy(np.asarray(d["rigid_object"], np.int64)).reshape(-1),
                   [int(i) for i in np.asarray(d["rigid_object_ids"]).reshape(-1)], P[..., :3, :3].clone(),
                   P[..., :3, 3].clone(), torch.from_numpy(np.asarray(d["rigid_present"], bool)).reshape(O, F))

    def transformed(self, center: np.ndarray, scale: float) -> "RigidLayer":
        """x -> (x - center) * scale for the world positions: the object frames keep their
        rotation, their points and sizes scale by `scale`, the translations map like points
        (with the inverse arguments it undoes a normalisation, as StaticLayer.transformed)."""
        c = torch.as_tensor(np.asarray(center), dtype=torch.float32)
        P = self.pose_matrices()
        p = {k: v.detach().clone() for k, v in self.params.items()}
        p["means"] = p["means"] * scale
        p["log_scales"] = p["log_scales"] + math.log(scale)
        p["pose_rot"].zero_()
        p["pose_trans"].zero_()
        return RigidLayer(p, self.object.clone(), list(self.object_ids), P[..., :3, :3].clone(),
                          (P[..., :3, 3] - c) * scale, self.present.clone())


def _slerp(R0: Tensor, R1: Tensor, s: float) -> Tensor:
    """The rotation a fraction s of the way from R0 to R1 [3,3] along the geodesic."""
    from scipy.spatial.transform import Rotation, Slerp

    key = Rotation.from_matrix(np.stack([R0.cpu().double().numpy(), R1.cpu().double().numpy()]))
    return torch.as_tensor(Slerp([0.0, 1.0], key)([s]).as_matrix()[0], dtype=R0.dtype, device=R0.device)
