"""The one shared COLMAP camera of a source, and which of its parameters may change.

The source's `camera.json` gives K [3,3] (COLMAP pixel convention, which pycolmap uses
natively), optionally OpenCV distortion [k1,k2,p1,p2,k3], and says whether K is known
(`K_source == "source"`) or a guess. A known K becomes a PINHOLE camera (OPENCV /
FULL_OPENCV when it has distortion) kept fixed unless `refine_intrinsics`; a guessed K
seeds a SIMPLE_RADIAL camera whose focal length and distortion bundle adjustment refines.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

from ..errors import DshgsError

# COLMAP models we can seed from a K, and how: params in the model's own order.
_FROM_K = {
    "SIMPLE_PINHOLE": lambda fx, fy, cx, cy: [0.5 * (fx + fy), cx, cy],
    "PINHOLE": lambda fx, fy, cx, cy: [fx, fy, cx, cy],
    "SIMPLE_RADIAL": lambda fx, fy, cx, cy: [0.5 * (fx + fy), cx, cy, 0.0],
    "RADIAL": lambda fx, fy, cx, cy: [0.5 * (fx + fy), cx, cy, 0.0, 0.0],
    "OPENCV": lambda fx, fy, cx, cy: [fx, fy, cx, cy, 0.0, 0.0, 0.0, 0.0],
    "FULL_OPENCV": lambda fx, fy, cx, cy: [fx, fy, cx, cy] + [0.0] * 8,
}
CAMERA_MODELS = ("auto",) + tuple(_FROM_K)


@dataclass(frozen=True)
class CameraSpec:
    """model: COLMAP model name; params: its parameters (pixels, COLMAP convention);
    known: K came from the source; refine: bundle adjustment may change focal length and
    distortion (the principal point is never refined: it is poorly constrained)."""

    model: str
    params: tuple[float, ...]
    width: int
    height: int
    known: bool
    refine: bool

    def colmap_camera(self, camera_id: int = 1) -> pycolmap.Camera:
        cam = pycolmap.Camera(model=self.model, width=self.width, height=self.height,
                              params=list(self.params), camera_id=camera_id)
        cam.has_prior_focal_length = self.known
        return cam

    def params_string(self) -> str:
        return ",".join(repr(float(p)) for p in self.params)


def camera_spec(camera: dict, model: str = "auto", refine_intrinsics: bool = False) -> CameraSpec:
    """The shared camera for `camera` (a source camera.json dict: width, height, K, K_source).

    model "auto": PINHOLE for a known K, SIMPLE_RADIAL for a guessed one. A guessed K is
    refined, whatever `refine_intrinsics` says (a guess must not stay fixed), unless the
    mapper's self-calibration comes out bogus (reconstruction._map_with_retries holds it then).
    """
    if model not in CAMERA_MODELS:
        raise DshgsError(f"04_sfm: camera_model {model!r} is not supported; use one of "
                         f"{', '.join(CAMERA_MODELS)}")
    try:
        width, height = int(camera["width"]), int(camera["height"])
    except (KeyError, TypeError, ValueError) as e:
        raise DshgsError("source camera.json lacks integer width/height; re-ingest the source") from e
    known = camera.get("K_source") == "source" and camera.get("K") is not None
    if camera.get("K") is not None:
        K = np.asarray(camera["K"], np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise DshgsError("source camera.json: K must be a finite [3,3] with positive focal "
                             "lengths; re-ingest the source")
    else:  # COLMAP's default prior
        from ..geometry.intrinsics import guess_K

        K = guess_K(width, height)
    # OpenCV's [k1, k2, p1, p2, k3] of a known camera (e.g. Waymo), when the source has it.
    dist = np.zeros(5)
    if known and camera.get("distortion") is not None:
        d = np.asarray(camera["distortion"], np.float64).ravel()
        if d.size > 5 or not np.all(np.isfinite(d)):
            raise DshgsError("source camera.json: distortion must be up to 5 finite numbers "
                             "[k1, k2, p1, p2, k3]; re-ingest the source")
        dist[:d.size] = d
    if model == "auto":
        if not known:
            model = "SIMPLE_RADIAL"
        elif not dist.any():
            model = "PINHOLE"
        else:
            model = "FULL_OPENCV" if dist[4] != 0 else "OPENCV"
    params = _FROM_K[model](K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    if model in ("OPENCV", "FULL_OPENCV"):
        params[4:8] = dist[:4]              # k1 k2 p1 p2 (same order in both models)
        if model == "FULL_OPENCV":
            params[8] = dist[4]             # k3
    elif dist.any():
        raise DshgsError(f"04_sfm: camera_model={model} cannot hold the source's distortion "
                         f"{dist.tolist()}; use camera_model=auto (OPENCV) or FULL_OPENCV")
    return CameraSpec(model=model, params=tuple(float(p) for p in params), width=width,
                      height=height, known=known, refine=bool(refine_intrinsics) or not known)


def K_of(camera: pycolmap.Camera) -> np.ndarray:
    """K [3,3] (COLMAP pixel convention) of a pycolmap camera; distortion is not in K."""
    return np.asarray(camera.calibration_matrix(), np.float64)


def describe(camera: pycolmap.Camera) -> dict:
    """JSON-able description: model, params (names and values), K."""
    return {"model": camera.model.name, "params": [float(p) for p in camera.params],
            "params_info": camera.params_info, "K": K_of(camera).tolist()}
