"""Stage 05 end to end on a `dshgs synth still` scene, with 04_sfm made from ground truth
(GT cameras, points back-projected from the GT depth) so that it does not depend on 04."""
import json

import numpy as np
import pytest
import torch

from dshgs import io
from dshgs.stage import Context
from stage_module import stage_module

W, H, FRAMES = 128, 72, 24
ITERS = 300


def _stage():
    return stage_module("05_static")


@pytest.fixture(scope="module")
def still(tmp_path_factory):
    from dshgs import synth
    from dshgs.synth.oracle import masks_from_scene, sfm_from_scene, source_from_scene

    root = tmp_path_factory.mktemp("still")
    scene = synth.generate("still", root / "scene", frames=FRAMES, size=(W, H), seed=0)
    src = source_from_scene(scene, root / "source")
    cls = masks_from_scene(scene, root / "03")
    sfm = sfm_from_scene(scene, root / "04", n_points=20000, seed=0)
    # frame 5 unregistered, as SfM sometimes leaves a frame out
    cams = json.loads((sfm / "cameras.json").read_text())
    cams["frames"][5]["world_to_camera"] = None
    (sfm / "cameras.json").write_text(json.dumps(cams))
    return scene, src, cls, sfm


def _run_still(still, out, **over):
    torch.set_num_threads(1)  # deterministic, and faster than 2 on a busy 2-core machine
    scene, src, cls, sfm = still
    stage = _stage()
    params = dict(stage.PARAMS, iterations=ITERS, densify_start=100, densify_until=1.0, densify_stop=250,
                  max_gaussians=30000, sh_degree=0, eval_every=100, checkpoint_every=0, **over)
    ctx = Context(out=out, inputs={"source": src, "03_classify": cls, "04_sfm": sfm},
                  params=params, show_progress=False)
    ctx.out.mkdir()
    counts = stage.run(ctx)
    return counts, json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="module")
def still_run(still, tmp_path_factory):
    out = tmp_path_factory.mktemp("still05") / "out"
    return (out, *_run_still(still, out))


def test_still_scene_trains_to_a_clean_static_model(still, still_run):
    scene, src, cls, sfm = still
    out, counts, m = still_run

    # held-out frames 4, 12, 20 (one in 8, mid-block), never trained on; measured 27.0 dB, SSIM 0.81 here at 300
    # steps (28.1 dB at 800, where 128x72 plateaus: bench/bench_static.py has the cpu
    # profile's >= 30 dB at 256x144)
    assert m["holdout"]["frames"] == 3
    assert m["holdout"]["psnr"] >= 26.0, m["holdout"]
    assert m["holdout"]["ssim"] >= 0.78, m["holdout"]
    assert m["train"]["psnr"] >= 26.0, m["train"]
    assert counts["psnr"] == m["holdout"]["psnr"]
    # the polish (polish.py) then trained the held-out frames' delivered render: measured
    # 27.6 -> 29.2 dB; 120 steps = 20 per held-out frame, each beside a trained one
    pol = m["polish"]
    assert pol["frames"] == 3 and pol["steps"] == 2 * 20 * (3 + 2)   # + the 2 (10 % of 20) trained worst
    worst = pol["worst_trained"]
    train_ids = {f["frame"] for f in m["frames"] if f["split"] == "train"}
    assert len(worst) == 2 and {w["frame"] for w in worst} <= train_ids
    assert worst[0]["psnr_before"] <= worst[1]["psnr_before"]
    # the frames fitted worst are the clip's first two (content few frames see); their extra
    # steps took them 26.17 -> 28.13 and 26.82 -> 28.38 dB (training size, static pixels)
    assert {w["frame"] for w in worst} == {0, 1}, worst
    for w in worst:
        assert w["psnr_after"] >= w["psnr_before"] + 1.0, worst
    assert pol["holdout_after"]["psnr"] >= m["holdout"]["psnr"] + 1.0, pol
    assert m["holdout"]["measured"] == "before the polish"
    held = [f["psnr"] for f in m["frames"] if f["split"] == "holdout"]
    assert abs(np.mean(held) - pol["holdout_after"]["psnr"]) < 1e-3   # the written renders are the polished ones
    assert counts["static_gaussians"] == m["gaussians"] > 20000   # densified beyond the init
    assert m["unregistered"] == [5] and counts["renders"] == FRAMES - 1

    # renders at every registered frame, at the frame size, match the frames
    files = sorted(p.name for p in (out / "render").glob("*.png"))
    assert files == [f"{i:05d}.png" for i in range(FRAMES) if i != 5]
    r = io.read_image(out / "render" / "00008.png").astype(np.float32) / 255
    f = io.read_image(src / "frames" / "00008.png").astype(np.float32) / 255
    assert r.shape == (H, W, 3)
    assert 10 * np.log10(1 / np.mean((r - f) ** 2)) >= 26.0
    alpha = io.read_image(out / "alpha" / "00008.png")[..., 0] / 255.0   # measured: mean 0.991
    assert alpha.mean() >= 0.98 and np.percentile(alpha, 1) >= 0.9   # an opaque background layer

    # curves: held-out PSNR rises during training
    c = json.loads((out / "curves.json").read_text())
    assert len(c["step"]) == ITERS and c["eval_step"] == [100, 200, 300]
    assert c["eval_psnr"][-1] > c["eval_psnr"][0] + 1.0
    assert (out / "curves.png").stat().st_size > 1000

    # static.ply is the checkpoint's model in world units
    from dshgs.gaussians.model import GaussianModel
    from dshgs.gaussians.ply import load_ply

    ply = load_ply(out / "static.ply")
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    model = GaussianModel.from_state(ck["model"])
    norm = ck["normalization"]
    world = model.means.detach().double() / norm["scale"] + torch.tensor(norm["center"]).double()
    assert len(ply) == len(model)
    assert torch.allclose(ply.means.double(), world, atol=1e-4)
    assert torch.allclose(ply.scales.double(), model.scales.detach().double() / norm["scale"], rtol=1e-4)
    # world-unit Gaussians sit on the GT surfaces: their depth in frame 8 is the GT depth
    T = np.asarray(json.loads((scene / "cameras.json").read_text())["frames"][8]["world_to_camera"])
    K = np.asarray(json.loads((scene / "cameras.json").read_text())["K"])
    X = ply.means.detach().double().numpy()
    op = ply.opacities.detach().numpy()
    cam = X @ T[:3, :3].T + T[:3, 3]
    uv = cam[:, :2] / cam[:, 2:] @ K[:2, :2].T + K[:2, 2]
    ok = (cam[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H) & (op > 0.5)
    depth = np.load(scene / "depth" / "00008.npy")
    gt = depth[uv[ok, 1].astype(int), uv[ok, 0].astype(int)]
    rel = np.abs(cam[ok, 2] - gt) / gt
    assert ok.sum() > 1000 and np.median(rel) < 0.02, (ok.sum(), np.median(rel))


def test_polish_trains_the_held_out_frames_without_costing_the_trained_ones(still, still_run, tmp_path):
    """The same run without the polish: the held-out numbers (measured before it) are the
    same, the trained frames lose nothing (measured 28.08 dB without, 28.46 with the worst-fitted ones polished too), the
    held-out frames' delivered renders gain (27.6 -> 29.2 dB)."""
    _, _, m = still_run
    _, m0 = _run_still(still, tmp_path / "out", polish_steps=0)
    assert m0["polish"]["steps"] == 0 and "measured" not in m0["holdout"]
    assert m0["holdout"]["psnr"] == pytest.approx(m["holdout"]["psnr"], abs=1e-3)
    assert m["train"]["psnr"] >= m0["train"]["psnr"] - 0.1, (m["train"], m0["train"])
    assert m["polish"]["holdout_after"]["psnr"] >= m0["holdout"]["psnr"] + 1.0
