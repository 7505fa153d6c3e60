"""A small real run for the export / render / viewer tests, built once per test process.

Stages 01-03 are the fakes of export_fakes (03 writes the ground-truth masks); 04 is
the ground truth in COLMAP's own format (a full model: a SIMPLE_RADIAL camera with real
distortion, every frame registered at its true pose, points from the true depth); 05 and 06
are the repository's real stages with short training. So every file the export reads is
in the format the real pipeline writes, and the Gaussians are real trained ones.

    p, store, scene = real_run(tmp_path_factory)
"""
from __future__ import annotations

import shutil
import textwrap
from pathlib import Path

import export_fakes as F
from dshgs.pipeline import Store, execute, load_pipeline, plan

REPO = Path(__file__).resolve().parents[1]
FRAMES, SIZE = 8, (128, 72)
K1 = -0.08  # SIMPLE_RADIAL distortion of 04's camera: undistortion must really move pixels
FAST = ["static.iterations=30", "static.eval_every=0", "static.checkpoint_every=0",
        "dynamic.iterations=30", "dynamic.checkpoint_every=0"]

GT_SFM = '''
def run(ctx):
    import numpy as np
    import pycolmap
    from dshgs.synth.oracle import sfm_from_scene
    scene = Path(ctx.params["scene"])
    sfm_from_scene(scene, ctx.out, n_points=1500)
    cams = io.read_json(ctx.out / "cameras.json")
    pts = pycolmap.Reconstruction(str(ctx.out / "sparse"))
    K = np.asarray(cams["K"], np.float64)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=cams["width"], height=cams["height"],
                          params=[0.5 * (K[0, 0] + K[1, 1]), K[0, 2], K[1, 2], ctx.params["k1"]], camera_id=1)
    rec.add_camera(cam)
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(cam.sensor_id)
    rec.add_rig(rig)
    for i, f in enumerate(cams["frames"]):
        fr = pycolmap.Frame(frame_id=i + 1, rig_id=1)
        im = pycolmap.Image(name=Path(f["file"]).name, camera_id=1, image_id=i + 1)
        fr.add_data_id(im.data_id)
        im.frame_id = i + 1
        rec.add_frame(fr)
        rec.add_image(im)
        rec.frame(i + 1).set_cam_from_world(1, pycolmap.Rigid3d(np.asarray(f["world_to_camera"])[:3, :]))
        rec.register_frame(i + 1)
    for p in pts.points3D.values():
        rec.add_point3D(p.xyz, pycolmap.Track(), p.color)
    shutil.rmtree(ctx.out / "sparse")
    io.write_colmap(ctx.out / "sparse", rec)
    return {"registered": len(cams["frames"]), "frames": len(cams["frames"])}
'''

_BUILT: dict = {}


def write_pipeline(root: Path, scene: Path, k1: float = K1) -> Path:
    """root/pipeline.yaml: fake 01-03, ground-truth 04, the repository's 05 and 06."""
    lines = ["version: 1", "default_profile: cpu", "stages:"]
    for name in ("01_sam2", "02_roma", "03_classify"):
        inputs, params, body = F.STAGES[name]
        d = root / "stages" / name
        d.mkdir(parents=True)
        (d / "stage.py").write_text(f"VERSION = 1\nINPUTS = {inputs}\nOUTPUTS = []\nPARAMS = {params}\n"
                                    + F.COMMON + textwrap.dedent(body))
        extra = f"\n    params: {{scene: '{scene}'}}" if "scene" in params else ""
        lines.append(f"  {name}:\n    needs: {inputs}{extra}")
    d = root / "stages" / "04_sfm"
    d.mkdir(parents=True)
    (d / "stage.py").write_text('VERSION = 1\nINPUTS = ["source", "03_classify"]\nOUTPUTS = []\n'
                                'PARAMS = {"scene": "", "k1": 0.0}\nimport shutil\n' + F.COMMON + GT_SFM)
    lines.append(f"  04_sfm:\n    needs: [source, 03_classify]\n    params: {{scene: '{scene}', k1: {k1}}}")
    for name, needs in (("05_static", "[source, 03_classify, 04_sfm]"),
                        ("06_dynamic", "[source, 01_sam2, 03_classify, 04_sfm, 05_static]")):
        shutil.copytree(REPO / "stages" / name, root / "stages" / name)
        lines.append(f"  {name}:\n    needs: {needs}")
    lines += ["profiles:", "  cpu: {}"]
    (root / "pipeline.yaml").write_text("\n".join(lines) + "\n")
    return root / "pipeline.yaml"


def real_run(tmp_path_factory, name: str = "real"):
    """(plan, store, scene) of the small real run, built once per process."""
    if name not in _BUILT:
        from dshgs.synth import generate

        root = tmp_path_factory.mktemp(f"export-world-{name}")
        scene = generate("courtyard", root / "scene", frames=FRAMES, size=SIZE, seed=0, progress=False)
        pipe = write_pipeline(root / "pipe", scene)
        store = Store(root / "artifacts")
        p, src = plan(load_pipeline(pipe), str(scene), store, name=name, sets=FAST)
        execute(p, src, store, progress=False)
        p, _ = plan(load_pipeline(pipe), str(scene), store, name=name, sets=FAST)
        _BUILT[name] = (p, store, scene)
    return _BUILT[name]
