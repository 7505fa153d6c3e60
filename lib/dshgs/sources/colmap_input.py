"""A COLMAP project as a source: SOURCE/images/ + SOURCE/sparse/0 (or SOURCE/sparse) holding
cameras, images and points3D (.bin or .txt).

What COLMAP's GUI / `colmap mapper` + `image_undistorter` leave, what the reference 3DGS
`train.py -s` takes, and what `dshgs export` writes to DIR/colmap. The frames are the
model's registered images (natural order of their names; an image file the model does not
register is left out and named in a warning); their poses are the input's own (COLMAP's
cam_from_world is OpenCV's world_to_camera), so stage 04 keeps them and only triangulates.
One shared camera: K from its focal length(s) and principal point, its OpenCV-style
distortion (SIMPLE_RADIAL, RADIAL, OPENCV) passed on as [k1, k2, p1, p2, k3].
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DshgsError
from ..io import read_image
from .base import Source, SourceOptions, check_same_size, list_images, natural_key, select

MODEL_FILES = ("cameras", "images", "points3D")


def model_dir(root: Path) -> Path | None:
    """sparse/0 or sparse when it holds a model, else None."""
    for d in (Path(root) / "sparse" / "0", Path(root) / "sparse"):
        if all((d / f"{n}.bin").is_file() for n in MODEL_FILES) or all((d / f"{n}.txt").is_file() for n in MODEL_FILES):
            return d
    return None


def is_colmap_project(root: Path) -> bool:
    return (Path(root) / "images").is_dir() and model_dir(root) is not None


def _K_and_distortion(cam, where: Path) -> tuple[np.ndarray, np.ndarray | None]:
    name, p = cam.model.name, [float(v) for v in cam.params]
    if name == "SIMPLE_PINHOLE":
        (f, cx, cy), d = p, None
        fx = fy = f
    elif name == "PINHOLE":
        (fx, fy, cx, cy), d = p, None
    elif name == "SIMPLE_RADIAL":
        f, cx, cy, k1 = p
        fx = fy = f
        d = [k1, 0, 0, 0, 0]
    elif name == "RADIAL":
        f, cx, cy, k1, k2 = p
        fx = fy = f
        d = [k1, k2, 0, 0, 0]
    elif name == "OPENCV":
        fx, fy, cx, cy, k1, k2, p1, p2 = p
        d = [k1, k2, p1, p2, 0]
    else:
        raise DshgsError(f"{where}: camera model {name} is not supported; undistort the project first "
                         "(colmap image_undistorter) or use SIMPLE_PINHOLE/PINHOLE/SIMPLE_RADIAL/RADIAL/OPENCV")
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    d = np.asarray(d, np.float64) if d is not None and any(d) else None
    return K, d


class ColmapProjectSource(Source):
    kind = "colmap"

    def __init__(self, root: Path, options: SourceOptions):
        import pycolmap

        from ..sfm.colmap_model import world_to_camera_of

        super().__init__(root, options)
        self._model = model_dir(self.root)
        try:
            rec = pycolmap.Reconstruction(str(self._model))
        except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeErrors
            raise DshgsError(f"{self._model}: not a readable COLMAP model ({e}); re-export it") from None
        if len(rec.cameras) != 1:
            raise DshgsError(f"{self._model}: {len(rec.cameras)} cameras; dshgs needs one shared camera")
        images = self.root / "images"
        reg = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: natural_key(im.name))
        absent = [im.name for im in reg if not (images / im.name).is_file()]
        if absent:
            raise DshgsError(f"{self._model} registers {absent[0]} (and {len(absent) - 1} more) but "
                             f"{images / absent[0]} does not exist; put the images there")
        names = {im.name for im in reg}
        self._skip(images, [{"file": f.name, "reason": "not registered in the COLMAP model"}
                            for f in list_images(images) if f.name not in names])
        keep = select(len(reg), options, self._model)
        reg = [reg[i] for i in keep]
        self.files = [images / im.name for im in reg]
        self.frame_names = [f.stem for f in self.files]
        self._set_native_size(check_same_size(self.files))
        cam = next(iter(rec.cameras.values()))
        K, self.distortion = _K_and_distortion(cam, self._model)
        if (cam.width, cam.height) != self.native_size:
            K = np.diag([self.native_size[0] / cam.width, self.native_size[1] / cam.height, 1.0]) @ K
        self._set_native_K(K)
        self.world_to_camera = [world_to_camera_of(im) for im in reg]
        self._model_files = sorted(p for p in self._model.iterdir() if p.stem in MODEL_FILES)

    def read_frame(self, i: int) -> np.ndarray:
        self._check_index(i)
        return self._finish(read_image(self.files[i]), self.files[i])

    def files_for_hash(self) -> list[Path]:
        return [*self.files, *self._model_files]
