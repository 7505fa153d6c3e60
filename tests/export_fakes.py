"""Helpers (no tests here) for the export and report tests: a pipeline of fake stages
01_sam2 ... 06_dynamic that write the agreed artifact formats (/tmp/stages.md) from a
synthetic scene's ground truth, with known errors, so that the export and `dshgs eval`
figures are known exactly:

  03 masks        = the GT masks                    -> masks J = F = 1
  04 cameras.json = the GT cameras, frame NULL_FRAME -> pose errors 0, n-1 registered
  05 renders      = GT background + STATIC_OFFSET    (clipped to 255)
  06 background   = GT background + BG_OFFSET; render = frame + RENDER_OFFSET;
     foreground   = RGBA frame with alpha = GT mask -> foreground J = 1
"""
from __future__ import annotations

import textwrap
from pathlib import Path

from dshgs.pipeline import Store, execute, load_pipeline, plan

FRAMES, SIZE = 6, (96, 64)
NULL_FRAME = 3
STATIC_OFFSET, BG_OFFSET, RENDER_OFFSET = 9, 6, 3
N_STATIC, N_DYNAMIC = 123, 45

COMMON = '''
from pathlib import Path
import json
import numpy as np
from dshgs import io

def _png(path, h=40, w=60, seed=0):
    rng = np.random.default_rng(seed)
    io.write_image(path, rng.integers(0, 255, (h, w, 3), dtype=np.uint8))

def _offset(img, k):
    return np.clip(img.astype(np.int32) + k, 0, 255).astype(np.uint8)

def _gt(ctx, sub, t):
    """The scene's ground-truth file of ingested frame t (through the source's frame names,
    so a strided source reads the right frames)."""
    return Path(ctx.params["scene"]) / sub / (Path(ctx.camera["frame_names"][t]).stem + ".png")
'''

STAGES = {
    "01_sam2": ('["source"]', '{"scene": "", "backend": "fake"}', '''
def run(ctx):
    inst = [{"id": i, "first": 0, "last": len(ctx.frames) - 1, "area": {"0": 100}, "score": 0.9} for i in (1, 2, 3, 4)]
    io.write_json(ctx.out / "instances.json", {"backend": ctx.params["backend"], "instances": inst})
    _png(ctx.out / "contact_sheet.png", seed=1)
    return {"instances": 4}
'''),
    "02_roma": ('["source"]', '{"backend": "fake"}', '''
def run(ctx):
    n = len(ctx.frames)
    io.write_json(ctx.out / "pairs.json", {"backend": ctx.params["backend"],
                  "pairs": [[i, i + 1] for i in range(n - 1)], "delta": 1, "stride": 1})
    _png(ctx.out / "matches.png", seed=2)
    return {"pairs": n - 1}
'''),
    "03_classify": ('["source", "01_sam2", "02_roma"]', '{"scene": "", "tau_density": 0.01, "densities_png": True}', '''
def run(ctx):
    for t, f in enumerate(ctx.frames):
        io.write_mask(ctx.out / "masks" / f"{t:05d}.png", io.read_mask(_gt(ctx, "masks", t)))
    tau = ctx.params["tau_density"]
    inst = [
        {"id": 1, "density": 1e-4, "density_rel": 0.002, "ratio": 0.05, "pairs_used": 5, "matches": 40,
         "consistent": 2, "bias_hit": False, "verdict": "dynamic", "why": "density_rel 0.002 < tau"},
        {"id": 2, "density": 2e-4, "density_rel": 0.004, "ratio": 0.1, "pairs_used": 5, "matches": 30,
         "consistent": 3, "bias_hit": False, "verdict": "dynamic", "why": "density_rel 0.004 < tau"},
        {"id": 3, "density": 0.05, "density_rel": 1.1, "ratio": 0.95, "pairs_used": 5, "matches": 400,
         "consistent": 380, "bias_hit": False, "verdict": "static", "why": "density_rel 1.1 >= tau"},
        {"id": 4, "density": 0.0, "density_rel": 0.0, "ratio": None, "pairs_used": 1, "matches": 2,
         "consistent": 0, "bias_hit": True, "verdict": "undecided", "why": "FAKE-UNDECIDED only 2 matches"},
    ]
    notes = ["K guessed: focal 1.2 x max side", "pair 0-1: FAKE-DEGENERATE degenerate camera motion, classified by homography residual",
             "pair 1-2: essential, 300 inliers"]
    io.write_json(ctx.out / "scores.json", {"criterion": "density", "params": {"tau_density": tau},
                                            "notes": notes, "instances": inst})
    io.write_json(ctx.out / "pairs.json", {"pairs": [{"i": 0, "j": 1, "model": "homography"},
                                                     {"i": 1, "j": 2, "model": "essential"},
                                                     {"i": 2, "j": 3, "model": "unusable"}]})
    if ctx.params["densities_png"]:
        _png(ctx.out / "densities.png", seed=3)
    return {"instances": 4, "dynamic_instances": 2, "pairs": 3, "pairs_homography": 1, "pairs_unusable": 1}
'''),
    "04_sfm": ('["source", "03_classify"]', '{"scene": "", "null_frame": 3, "mode": "incremental"}', '''
def run(ctx):
    import pycolmap
    cams = io.read_json(Path(ctx.params["scene"]) / "cameras.json")
    by_stem = {Path(fr["file"]).stem: fr for fr in cams["frames"]}
    cams["frames"] = [dict(by_stem[Path(n).stem], file=f"frames/{t:05d}.png")
                      for t, n in enumerate(ctx.camera["frame_names"])]
    cams["frames"][ctx.params["null_frame"]]["world_to_camera"] = None
    io.write_json(ctx.out / "cameras.json", cams)
    io.write_colmap(ctx.out / "sparse", pycolmap.Reconstruction())
    n = len(cams["frames"])
    io.write_json(ctx.out / "registration.json", {"mode": ctx.params["mode"], "registered": n - 1, "frames": n})
    io.write_json(ctx.out / "normalization.json", {"center": [0.0, 0.0, 0.0], "scale": 0.5})
    _png(ctx.out / "trajectory.png", seed=4)
    ctx.log.warning("FAKE-LOGWARN frame 00003 could not be registered")
    return {"registered": n - 1, "frames": n}
'''),
    "05_static": ('["source", "03_classify", "04_sfm"]', '{"scene": "", "n": 123}', '''
def run(ctx):
    for t, f in enumerate(ctx.frames):
        io.write_image(ctx.out / "render" / f"{t:05d}.png", _offset(io.read_image(_gt(ctx, "background", t)), 9))
    n = ctx.params["n"]
    props = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
             "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    head = "ply\\nformat binary_little_endian 1.0\\nelement vertex %d\\n" % n
    head += "".join("property float %s\\n" % p for p in props) + "end_header\\n"
    with open(ctx.out / "static.ply", "wb") as fh:
        fh.write(head.encode())
        fh.write(np.zeros((n, len(props)), "<f4").tobytes())
    steps = list(range(0, 100, 10))
    io.write_json(ctx.out / "curves.json", {"step": steps, "loss": [1.0 / (s + 1) for s in steps],
                                            "psnr": [15 + s / 10 for s in steps]})
    poses = {"enabled": True, "median_rotation_deg": 0.2, "max_rotation_deg": 0.7, "median_translation": 0.004,
             "max_translation": 0.01,
             "frames": {str(t): ({"how": "fitted", "l1_before": 0.11, "l1_after": 0.05} if t % 4 == 0 else
                                 {"how": "trained"}) | {"rotation_deg": 0.1 * (t + 1), "translation": 0.002 * t}
                        for t in range(len(ctx.frames))}}
    io.write_json(ctx.out / "metrics.json", {"psnr": 30.5, "ssim": 0.91, "gaussians": n, "pose_refinement": poses})
    _png(ctx.out / "curves.png", seed=5)
    (ctx.out / "checkpoint.pt").write_bytes(b"fake")
    return {"gaussians": n}
'''),
    "06_dynamic": ('["source", "03_classify", "04_sfm", "05_static"]', '{"scene": "", "moving": True, "n": 45}', '''
def run(ctx):
    moving = ctx.params["moving"]
    for t, f in enumerate(ctx.frames):
        frame = io.read_image(f)
        io.write_image(ctx.out / "render" / f"{t:05d}.png", _offset(frame, 3))
        io.write_image(ctx.out / "background" / f"{t:05d}.png", _offset(io.read_image(_gt(ctx, "background", t)), 6))
        if moving:
            alpha = np.where(io.read_mask(_gt(ctx, "masks", t)), 255, 0).astype(np.uint8)
            io.write_rgba(ctx.out / "foreground" / f"{t:05d}.png", np.dstack([frame, alpha]))
            io.write_mask(ctx.out / "alpha" / f"{t:05d}.png", alpha > 0)
    if moving:
        n = ctx.params["n"]
        io.write_npz(ctx.out / "dynamic.npz", {"means": np.zeros((n, 3), np.float32),
                                               "times": np.zeros((n,), np.float32)})
    io.write_json(ctx.out / "curves.json", [{"step": s, "loss": 0.5 / (s + 1), "psnr": 20 + s / 10}
                                            for s in range(0, 50, 5)])
    io.write_json(ctx.out / "metrics.json", {"train": {"psnr": 28.25}})
    return {"dynamic_gaussians": ctx.params["n"]} if moving else {}
'''),
}


def write_fake_pipeline(root: Path, scene: Path) -> Path:
    """root/pipeline.yaml + root/stages/NN_x/stage.py; returns the pipeline.yaml path."""
    lines = ["version: 1", "default_profile: cpu", "stages:"]
    for name, (inputs, params, body) in STAGES.items():
        d = root / "stages" / name
        d.mkdir(parents=True, exist_ok=True)
        code = f"VERSION = 1\nINPUTS = {inputs}\nOUTPUTS = []\nPARAMS = {params}\n" + COMMON + textwrap.dedent(body)
        (d / "stage.py").write_text(code)
        needs = inputs
        scene_param = f"params: {{scene: '{scene}'}}" if "scene" in params else ""
        lines.append(f"  {name}:\n    needs: {needs}" + (f"\n    {scene_param}" if scene_param else ""))
    lines += ["profiles:", "  cpu: {}"]
    (root / "pipeline.yaml").write_text("\n".join(lines) + "\n")
    return root / "pipeline.yaml"


def make_scene(path: Path, scene: str = "courtyard") -> Path:
    from dshgs.synth import generate

    return generate(scene, path, frames=FRAMES, size=SIZE, seed=0, progress=False)


def run_fake(pipeline_yaml: Path, scene: Path, store: Store, name: str = "fake", **kw):
    """Plan and execute the fake pipeline on `scene`; returns the Plan."""
    p, src = plan(load_pipeline(pipeline_yaml), str(scene), store, name=name, **kw)
    execute(p, src, store, progress=False)
    return p


_BUILT: dict = {}


def built(tmp_path_factory, name: str = "full", **kw):
    """(plan, store, export folder, scene) of a fake run, built once per test session and
    variant: "full" (every stage), "partial" (until 03_classify), or any name with plan kwargs."""
    if "world" not in _BUILT:
        root = tmp_path_factory.mktemp("fake-world")
        scene = make_scene(root / "scene")
        _BUILT["world"] = (root, scene, write_fake_pipeline(root / "pipe", scene))
    root, scene, pipe = _BUILT["world"]
    if name not in _BUILT:
        from dshgs.export import export

        kw = {"partial": {"until": "03_classify"}}.get(name, kw)
        store = Store(root / f"art-{name}")
        p = run_fake(pipe, scene, store, **kw)
        _BUILT[name] = (p, store, export(p, store, root / f"out-{name}"), scene)
    return _BUILT[name]


def world(tmp_path_factory):
    """(root, scene, pipeline.yaml) shared by the session."""
    built(tmp_path_factory)
    return _BUILT["world"]


def plan_only(pipeline_yaml: Path, scene: Path, store: Store, name: str = "fake", **kw):
    p, _ = plan(load_pipeline(pipeline_yaml), str(scene), store, name=name, **kw)
    return p
