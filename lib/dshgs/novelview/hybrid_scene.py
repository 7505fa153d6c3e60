"""The reconstructed hybrid scene of a run, read back from its stage artifacts.

    scene = load_hybrid(plan, store)      # needs 04_sfm and 05_static; 06_dynamic if it ran
    scene.static      StaticLayer, normalised frame: 05's model plus 06's demoted Gaussians
    scene.dynamic     Gaussians4D (normalised frame) or None (06 has not run / nothing moves)
    scene.viewmats    [F,4,4] normalised world_to_camera of every frame (an unregistered
                      frame has the nearest registered camera, as 06 renders it)
    scene.registered  [F] bool; scene.K [3,3] at width x height; scene.times [F]

Everything stays in the normalised frame stage 05 trained in (the one 06 read), so a
render here goes through exactly the code and numbers 06 used for `render/`; world units
are one `Normalization.undo` away (`scene.norm`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..errors import DshgsError
from ..gaussians4d.rigid import RigidLayer
from ..gaussians4d.model import Gaussians4D
from ..gaussians4d.static_layer import StaticLayer, load_static
from ..train.cameras import Normalization, refined_cameras_json


@dataclass
class HybridScene:
    static: StaticLayer
    dynamic: Gaussians4D | None
    norm: Normalization
    viewmats: Tensor        # [F,4,4] float32, normalised world_to_camera
    registered: Tensor      # [F] bool
    K: Tensor               # [3,3] float32 for width x height (COLMAP pixel convention)
    width: int
    height: int
    times: Tensor           # [F] normalised time of each frame
    background: Tensor      # [3] colour behind the static layer (05's render background)
    frames: list[Path]      # the ingested frames
    fps: float

    @property
    def n_frames(self) -> int:
        return int(self.viewmats.shape[0])

    def K_at(self, width: int, height: int) -> Tensor:
        """K for another image size (COLMAP convention: scale per axis, no offset)."""
        S = torch.tensor([[width / self.width, 0, 0], [0, height / self.height, 0], [0, 0, 1]],
                         dtype=self.K.dtype)
        return S @ self.K

    def time_of(self, frame: float) -> float:
        """Normalised time of a (fractional) frame index: frame / (F - 1)."""
        return float(frame) / max(self.n_frames - 1, 1)


def load_hybrid(p, store) -> HybridScene:
    """The scene of plan `p` (a `dshgs.pipeline.runner.Plan`) from `store`'s artifacts."""
    from ..export.locate import artifact_of

    src, sfm, st = (artifact_of(p, store, s) for s in ("source", "04_sfm", "05_static"))
    missing = [name for name, a in (("source", src), ("04_sfm", sfm), ("05_static", st)) if a is None]
    if missing:
        raise DshgsError(f"{p.dataset}: {', '.join(missing)} has not run, so there is no scene to "
                         f"show; run `dshgs run {p.source_path} --name {p.dataset}` first")
    return hybrid_from_artifacts(src, sfm, st, artifact_of(p, store, "06_dynamic"))


def hybrid_from_artifacts(src: Path, sfm: Path, st: Path, dyn_dir: Path | None) -> HybridScene:
    """The scene from the artifact folders of source, 04_sfm, 05_static and (or None) 06_dynamic."""
    from ..export.locate import read_json_or_none
    from ..dynamic.training_views import load_scene

    blob = None
    if dyn_dir is not None and (dyn_dir / "checkpoint.pt").is_file():
        try:
            blob = torch.load(dyn_dir / "checkpoint.pt", map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - named in the error below
            raise DshgsError(f"{dyn_dir / 'checkpoint.pt'}: cannot be read ({e}); re-run 06_dynamic "
                             f"(dshgs run ... --force 06_dynamic)") from None
    frames = sorted((src / "frames").glob("*.png"))
    norm_json = blob.get("normalization") if isinstance(blob, dict) else None
    loaded = load_static(st, _norm_of(sfm, norm_json))
    norm_json = norm_json or loaded.normalization
    sc = load_scene(frames, None, sfm, 0, norm_json, refined_cameras_json(st))  # as 06 trained
    static, background = loaded.layer, loaded.background
    dynamic = None
    if isinstance(blob, dict):
        if (blob.get("config") or {}).get("mode") == "all4d":  # 06's baseline: no static layer, black
            static, background = StaticLayer.empty(static.sh_degree), torch.zeros(3)
        demoted = blob.get("demoted")
        if isinstance(demoted, dict) and len(np.asarray(demoted.get("means", []))):
            static = static.cat(StaticLayer.from_arrays(demoted))
        model = Gaussians4D.from_state_dict(blob["model"])
        if blob.get("rigid") is not None:  # the rigid movers, drawn with the 4D layer
            model.extra["rigid"] = RigidLayer.from_state_dict(blob["rigid"])
        dynamic = model if model.has_content() else None
    cam = read_json_or_none(src / "camera.json") or {}
    return HybridScene(static, dynamic, sc.norm, sc.viewmats, sc.registered, sc.full_K.float(),
                       sc.full_width, sc.full_height, sc.times, background, frames,
                       float(cam.get("fps") or 10.0))


def _norm_of(sfm: Path, norm_json: dict | None) -> Normalization:
    from ..train.cameras import read_normalization

    if norm_json is not None:
        return Normalization(np.asarray(norm_json["center"], np.float64).reshape(3),
                             float(norm_json["scale"]))
    return read_normalization(Path(sfm) / "normalization.json")
