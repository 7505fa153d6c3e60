"""Points from the source's own cameras (e.g. Waymo ego poses): triangulate, do not estimate.

The poses are kept exactly; only 3D points (and, for a guessed K, the intrinsics) are
fitted to the verified matches.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from .camera import CameraSpec
from .colmap import incremental_options, quiet
from .colmap_model import reconstruction_with_poses


def triangulate_known(database: Path, image_dir: Path, work_dir: Path, spec: CameraSpec,
                      world_to_camera: dict[str, np.ndarray], num_threads: int, seed: int
                      ) -> pycolmap.Reconstruction:
    """A model with the given poses (by image name) and points triangulated from the matches."""
    work_dir.mkdir(parents=True, exist_ok=True)
    rec = reconstruction_with_poses(database, spec.colmap_camera(), world_to_camera)
    opts = incremental_options(spec, num_threads, seed, min_model_size=1)
    with quiet():
        return pycolmap.triangulate_points(rec, str(database), str(image_dir), str(work_dir),
                                           clear_points=True, options=opts,
                                           refine_intrinsics=spec.refine)
