"""A synth hard case run through 01 (classical masks), 02 (dense chained matches), 03 (the
two-view first pass) and the multi-view verification of 04 with the scene's exact cameras and
static points from its exact depth (so a test measures the verification, not COLMAP's luck
on a small clip). Shared by tests/suites/test_motion_*.py."""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from dshgs import io
from dshgs.motion.twoview import classify_sequence
from dshgs.motion.twoview.config import ClassifyConfig
from dshgs.params import configure
from dshgs.eval.metrics import jaccard
from dshgs.masks import get_backend, load_frames
from dshgs.match.delta import auto_delta
from dshgs.match.dense import DenseFlowMatcher
from dshgs.sfm.reconstruction import SfmResult
from dshgs.motion.multiview.refine import verify_masks
from dshgs.sfm.config import SfmConfig
from dshgs.synth import build_scene, generate
from dshgs.synth.render import object_ids


@dataclass
class MotionRun:
    gt: list[np.ndarray]
    first: list[np.ndarray]
    verified: list[np.ndarray]
    report: object
    ids: list[np.ndarray]

    @staticmethod
    def J(masks, gts) -> float:
        return float(np.mean([jaccard(m, g) for m, g in zip(masks, gts)]))

    @staticmethod
    def fp(masks, gts) -> float:
        """Mean share of the frame called dynamic outside the ground truth."""
        return float(np.mean([(m & ~g).mean() for m, g in zip(masks, gts)]))


def exact_sfm(scene: Path, n_points: int = 6000, seed: int = 0) -> SfmResult:
    """An SfmResult with the scene's cameras and static points back-projected from its
    depth at pixels outside the moving objects (and their shadows)."""
    cams = json.loads((scene / "cameras.json").read_text())
    W, H = cams["width"], cams["height"]
    K = np.asarray(cams["K"], np.float64)
    w2c = [np.asarray(f["world_to_camera"], np.float64) for f in cams["frames"]]
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    rec.add_camera(pycolmap.Camera(model="PINHOLE", width=W, height=H,
                                   params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=1))
    per = n_points // len(w2c)
    for t, T in enumerate(w2c):
        depth = np.load(scene / "depth" / f"{t:05d}.npy")
        moving = io.read_mask(scene / "masks" / f"{t:05d}.png")
        r, c = np.nonzero(~moving & np.isfinite(depth) & (depth < 1e3))
        pick = rng.choice(len(r), min(per, len(r)), replace=False)
        r, c = r[pick], c[pick]
        z = depth[r, c]
        cam = np.stack([(c + 0.5 - K[0, 2]) / K[0, 0] * z, (r + 0.5 - K[1, 2]) / K[1, 1] * z, z], 1)
        X = (cam - T[:3, 3]) @ T[:3, :3]  # R^T (x - t)
        for x in X:
            rec.add_point3D(x, pycolmap.Track(), np.zeros(3, np.uint8))
    return SfmResult("known", rec, w2c, [f["file"] for f in cams["frames"]], (W, H), None, {})


def pipeline_03_config() -> ClassifyConfig:
    """03's params as `dshgs run` resolves them (pipeline.yaml's default profile): the
    evidence rules the pipeline runs with (issue 41), not the bare library defaults."""
    from dshgs.pipeline.config import load_pipeline

    params = load_pipeline(Path(__file__).resolve().parents[1] / "pipeline.yaml").resolve()["03_classify"]
    return configure(ClassifyConfig, **params)


def run_scene(root: Path, name: str, frames: int, size: tuple[int, int],
              instances: str = "classical") -> MotionRun:
    """instances: `classical` (stage 01's weights-free backend, the default) or `objects`
    (the scene's own object ids, synth.render.object_ids: what a perfect instance segmenter
    such as SAM2 would give, so that 03 and 04 are measured apart from stage 01)."""
    # one sample per pixel: 4 x faster to render, the same geometry
    scene = generate(name, root / name, frames=frames, size=size, seed=0, samples_per_side=1)
    paths = sorted((scene / "frames").glob("*.png"))
    imgs = load_frames(paths)
    gts = [io.read_mask(p) for p in sorted((scene / "masks").glob("*.png"))]
    if instances == "objects":
        spec = build_scene(name, frames=frames, size=size, seed=0)
        ids = [object_ids(spec, t) for t in range(frames)]
    else:
        ids = get_backend("classical").run(imgs).ids
    delta, _, hop = auto_delta(len(imgs), lambda t: imgs[t])
    m = DenseFlowMatcher(chain=True, hop=hop)
    pairs = []
    for i in range(len(imgs) - delta):
        r = m.match_in_sequence(i, i + delta, lambda t: imgs[t], seed=i)
        pairs.append({"i": i, "j": i + delta, "ptsA": r.ptsA, "ptsB": r.ptsB,
                      "certainty": r.certainty})
    W, H = size
    log = logging.getLogger("test.motion")
    K = np.asarray(json.loads((scene / "cameras.json").read_text())["K"], np.float64)
    res03 = classify_sequence(list(ids), pairs, K, K_known=True, frame_size=(W, H),
                              image=lambda t: imgs[t], log=log, cfg=pipeline_03_config())
    first = [res03.mask(t) for t in range(len(imgs))]
    sfm = exact_sfm(scene)
    verified, rep, _ = verify_masks(sfm, first, list(ids), pairs, SfmConfig(), log,
                                    image=lambda t: imgs[t])
    return MotionRun(gts, first, verified, rep, list(ids))
