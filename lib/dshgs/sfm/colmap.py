"""pycolmap steps: SIFT extraction (with masks), matching, and incremental or global mapping;
the import and verification around features made outside COLMAP (learned.py).

Every function takes the COLMAP database path and plain options, runs on the CPU, and
returns what it made; none of them decides anything (that is `reconstruction.py`'s job).
Image names are the frame file names ("00000.png"); the image folder is the source's
frames/ folder, read in place.
"""
from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from pathlib import Path

import pycolmap

from .camera import CameraSpec

from .config import MAPPERS, MATCHERS  # noqa: E402,F401  (the choices live with the typed params)
# A clip this short is matched exhaustively under matcher "auto": every pair costs little
# and non-neighbouring frames then help to close the loop.
EXHAUSTIVE_MAX_FRAMES = 40


@contextlib.contextmanager
def quiet(level: int = 1):
    """Only let COLMAP's glog messages of `level` and above through (1 = WARNING)."""
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def extract(database: Path, image_dir: Path, image_names: list[str], spec: CameraSpec,
            mask_dir: Path | None, max_num_features: int, num_threads: int) -> None:
    """SIFT features of `image_names` (in `image_dir`) into a new database, one shared camera.

    mask_dir: COLMAP masks (`<name>.png`, 0 = ignore) or None for no masks.
    """
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = spec.model
    reader.camera_params = spec.params_string()
    if mask_dir is not None:
        reader.mask_path = str(mask_dir)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = num_threads
    extraction.use_gpu = False
    extraction.sift.max_num_features = int(max_num_features)
    with quiet():
        pycolmap.extract_features(str(database), str(image_dir), image_names=list(image_names),
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=extraction, device=pycolmap.Device.cpu)
    _finish_import(database, image_names, spec)


def import_images(database: Path, image_dir: Path, image_names: list[str], spec: CameraSpec) -> None:
    """`image_names` into a new database without features, one shared camera: for features
    made outside COLMAP (learned.py writes their keypoints and matches)."""
    pycolmap.Database.open(str(database)).close()  # import_images wants the file to exist
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = spec.model
    reader.camera_params = spec.params_string()
    with quiet():
        pycolmap.import_images(str(database), str(image_dir), camera_mode=pycolmap.CameraMode.SINGLE,
                               image_names=list(image_names), options=reader)
    _finish_import(database, image_names, spec)


def _finish_import(database: Path, image_names: list[str], spec: CameraSpec) -> None:
    renumber_images(database, image_names)
    if not spec.known:
        # COLMAP treats a camera with camera_params as calibrated (prior focal length) and
        # would verify pairs with an essential matrix; a guessed K must not be trusted so.
        db = pycolmap.Database.open(str(database))
        try:
            for cam in db.read_all_cameras():
                cam.has_prior_focal_length = False
                db.update_camera(cam)
        finally:
            db.close()


def verify_matches(database: Path, num_threads: int, seed: int) -> None:
    """Geometric verification (two-view geometries) of every pair with matches in the
    database: what COLMAP's matchers do after matching, for matches written from outside."""
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = num_threads
    geometry = pycolmap.TwoViewGeometryOptions()
    geometry.ransac.random_seed = seed
    with quiet():
        pycolmap.geometric_verification(str(database), verifier_options=verifier,
                                        two_view_geometry_options=geometry)


def renumber_images(database: Path, image_names: list[str]) -> None:
    """Number images (and their frames) 1..N in the order of `image_names`. Extraction
    threads insert images in the order they finish, so without this the ids, and every
    file of the model, would depend on thread timing. Run before matching: pair ids derive
    from image ids, and only features exist yet."""
    import sqlite3

    con = sqlite3.connect(str(database))
    try:
        ids = dict(con.execute("SELECT name, image_id FROM images"))
        order = [ids[n] for n in image_names if n in ids]
        if order == list(range(1, len(order) + 1)):
            return
        new = {old: k + 1 for k, old in enumerate(order)}
        frame_of = dict(con.execute("SELECT data_id, frame_id FROM frame_data WHERE sensor_type = 0"))
        big = 1 + max([*ids.values(), *frame_of.values(), len(order)])

        def renumber(table: str, col: str, mapping: dict, where: str = "") -> None:
            # to new + big first (above every old id, so no row is hit twice), then down by big
            con.executemany(f"UPDATE {table} SET {col} = ? WHERE {col} = ?{where}",
                            [(b + big, a) for a, b in mapping.items()])
            con.execute(f"UPDATE {table} SET {col} = {col} - ? WHERE {col} >= ?{where}", (big, big))

        with con:  # one transaction: all or nothing
            for table, col, where in (("images", "image_id", ""), ("keypoints", "image_id", ""),
                                      ("descriptors", "image_id", ""),
                                      ("pose_priors", "corr_data_id", " AND corr_sensor_type = 0"),
                                      ("frame_data", "data_id", " AND sensor_type = 0")):
                renumber(table, col, new, where)
            if len(set(frame_of.values())) == len(frame_of):  # one image per frame (no rigs): frame k holds image k
                frames = {frame_of[old]: new[old] for old in new if old in frame_of}
                renumber("frames", "frame_id", frames)
                renumber("frame_data", "frame_id", frames)
    finally:
        con.close()


def resolve_matcher(matcher: str, num_frames: int) -> str:
    """"auto" -> exhaustive for clips of at most EXHAUSTIVE_MAX_FRAMES frames, else sequential."""
    if matcher == "auto":
        return "exhaustive" if num_frames <= EXHAUSTIVE_MAX_FRAMES else "sequential"
    return matcher


def match(database: Path, matcher: str, overlap: int, num_threads: int, seed: int) -> None:
    """Match and geometrically verify image pairs. matcher: "sequential" (each frame with
    its `overlap` successors, plus quadratic-spaced ones; no loop detection: it needs a
    vocabulary tree) or "exhaustive" (all pairs)."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    matching.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    with quiet():
        if matcher == "sequential":
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = int(overlap)
            pairing.quadratic_overlap = True
            pairing.loop_detection = False
            pycolmap.match_sequential(str(database), matching_options=matching, pairing_options=pairing,
                                      verification_options=verification, device=pycolmap.Device.cpu)
        elif matcher == "exhaustive":
            pycolmap.match_exhaustive(str(database), matching_options=matching,
                                      verification_options=verification, device=pycolmap.Device.cpu)
        else:
            raise ValueError(f"unknown matcher {matcher!r}")


def incremental_options(spec: CameraSpec, num_threads: int, seed: int, min_model_size: int
                         ) -> pycolmap.IncrementalPipelineOptions:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = num_threads
    opts.random_seed = seed
    opts.multiple_models = True  # disconnected parts become separate models; we keep the largest
    opts.min_model_size = int(min_model_size)
    opts.extract_colors = True
    opts.ba_refine_focal_length = spec.refine
    opts.ba_refine_extra_params = spec.refine
    opts.ba_refine_principal_point = False
    opts.mapper.abs_pose_refine_focal_length = spec.refine
    opts.mapper.abs_pose_refine_extra_params = spec.refine
    opts.mapper.random_seed = seed
    opts.triangulation.random_seed = seed
    return opts


class MapperStopped(Exception):
    """Raised from a registration callback to end an incremental mapping run early."""


def map_incremental(database: Path, image_dir: Path, out_dir: Path, spec: CameraSpec, num_threads: int,
                    seed: int, min_model_size: int, image_names: list[str] | None = None,
                    stop_when: Callable[[pycolmap.Reconstruction], str | None] | None = None
                    ) -> tuple[list[pycolmap.Reconstruction], str | None]:
    """Incremental SfM (COLMAP mapper); (the models found, largest (most images) first, and
    why the run was stopped early or None). image_names: map only these images (None: all).
    stop_when(model): asked after every registration with the model being grown; a reason
    (not None) ends the run there and the models so far are returned as they are."""
    from ..progress import LogProgress

    out_dir.mkdir(parents=True, exist_ok=True)
    opts = incremental_options(spec, num_threads, seed, min_model_size)
    opts.image_path = str(image_dir)
    if image_names:
        opts.image_names = list(image_names)
    # COLMAP's own log is quieted; a line every 30 s with the registrations so far replaces it
    # (no total: the mapper may start over, and every model it grows counts)
    n_images = len(image_names) if image_names else len(image_ids_by_name(database))
    bar = LogProgress(None, desc=f"04_sfm mapper: image registrations ({n_images} images, "
                                 "all models and attempts)", log=logging.getLogger("dshgs.04_sfm.mapper"))
    manager = pycolmap.ReconstructionManager()
    stopped: str | None = None

    def registered(k: int) -> None:
        bar.update(k)
        if stop_when is not None and manager.size():
            why = stop_when(manager.get(manager.size() - 1))  # the model being grown is the last one
            if why:
                raise MapperStopped(why)

    db = pycolmap.Database.open(str(database))
    try:
        pipeline = pycolmap.IncrementalPipeline(opts, db, manager)
        cb = pycolmap.IncrementalPipelineCallback
        pipeline.add_callback(cb.INITIAL_IMAGE_PAIR_REG_CALLBACK, lambda: registered(2))
        pipeline.add_callback(cb.NEXT_IMAGE_REG_CALLBACK, lambda: registered(1))
        with quiet():
            try:
                pipeline.run()
            except MapperStopped as e:  # pybind11 hands the callback's exception back through run()
                stopped = str(e)
    finally:
        db.close()
    manager.write(str(out_dir))
    models = [manager.get(i) for i in range(manager.size())]
    return sorted(models, key=lambda r: r.num_reg_images(), reverse=True), stopped


def map_global(database: Path, image_dir: Path, out_dir: Path, spec: CameraSpec, num_threads: int,
               seed: int, min_model_size: int, image_names: list[str] | None = None
               ) -> list[pycolmap.Reconstruction]:
    """Global SfM (GLOMAP: rotation averaging, global positioning, bundle adjustment).

    With a guessed K the view graph is calibrated first (focal lengths from the fundamental
    matrices, pairs upgraded to calibrated in the database), as COLMAP advises: the global
    mapper relies on focal-length priors. image_names: map only these images (None: all)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if spec.refine and not spec.known:  # a held guess stays as it is
        calib = pycolmap.ViewGraphCalibrationOptions()
        calib.random_seed = seed
        with quiet():
            pycolmap.calibrate_view_graph(str(database), calib)
    opts = pycolmap.GlobalPipelineOptions()
    opts.num_threads = num_threads
    opts.random_seed = seed
    opts.multiple_models = True
    opts.min_model_size = int(min_model_size)
    if image_names:
        opts.image_names = list(image_names)
    opts.mapper.num_threads = num_threads
    opts.mapper.random_seed = seed
    opts.mapper.global_positioning.use_gpu = False
    opts.mapper.bundle_adjustment.ceres.use_gpu = False
    opts.mapper.bundle_adjustment.refine_focal_length = spec.refine
    opts.mapper.bundle_adjustment.refine_extra_params = spec.refine
    opts.mapper.bundle_adjustment.refine_principal_point = False
    with quiet():
        models = pycolmap.global_mapping(str(database), str(image_dir), str(out_dir), opts)
    return sorted(models.values(), key=lambda r: r.num_reg_images(), reverse=True)


def image_ids_by_name(database: Path) -> dict[str, int]:
    db = pycolmap.Database.open(str(database))
    try:
        return {im.name: im.image_id for im in db.read_all_images()}
    finally:
        db.close()


def match_pairs(database: Path, pair_list: Path, num_threads: int, seed: int) -> None:
    """Match and geometrically verify the image pairs listed in `pair_list` (one
    'name_i name_j' per line; frame_select.write_pair_list); pairs already matched in the
    database are skipped by COLMAP, so a second list only adds what is new."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    matching.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pair_list)
    with quiet():
        pycolmap.match_image_pairs(str(database), matching_options=matching, pairing_options=pairing,
                                   verification_options=verification, device=pycolmap.Device.cpu)
