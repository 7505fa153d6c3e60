"""Stage 05 excludes the dynamic pixels: on a synth courtyard (two moving boxes) with the
ground-truth dynamic masks as the 03_classify input, the static model leaves the volume
the boxes sweep empty; trained on the same frames without masks, it fills it."""
import numpy as np
import pytest
import torch

W, H, FRAMES = 96, 54, 16
ITERS = 240


@pytest.fixture(scope="module")
def courtyard(tmp_path_factory):
    synth = pytest.importorskip("dshgs.synth")
    from dshgs.train.ground_truth import sfm_from_scene

    root = tmp_path_factory.mktemp("courtyard")
    scene = synth.generate("courtyard", root / "scene", frames=FRAMES, size=(W, H), seed=0)
    # a real 04_sfm extracts features outside the dynamic masks: no points on the movers
    sfm = sfm_from_scene(scene, root / "04", n_points=6000, seed=0, static_only=True)
    return scene, sfm


def _train(scene, sfm, use_masks: bool):
    from dshgs.train.cameras import load_cameras, read_normalization
    from dshgs.train.data import load_frames, load_points, static_weights
    from dshgs.train.outputs import world_model
    from dshgs.train.static import TrainConfig, TrainData, split_holdout, train_static

    norm = read_normalization(sfm / "normalization.json")
    frames = sorted((scene / "frames").glob("*.png"))
    cams = load_cameras(sfm / "cameras.json", norm, FRAMES)
    images = load_frames(frames, cams.frame_ids, W, H)
    weights, frac = static_weights(scene / "masks" if use_masks else None, cams.frame_ids,
                                   (W, H), W, H, dilate_px=1)
    train, _ = split_holdout(cams.frame_ids, 0)
    xyz, rgb = load_points(sfm / "sparse")
    cfg = TrainConfig(iterations=ITERS, densify_start=60, densify_every=60, densify_stop=200,
                      sh_degree=0, max_gaussians=40000, seed=0, eval_every=0)
    res = train_static(TrainData(images, weights.bool(), cams, train, []), norm.apply(xyz), rgb, cfg)
    return world_model(res.model, norm), float(np.mean(frac))


def _densities(model, scene):
    from dshgs.train.ground_truth import inside_moving_boxes, swept_volume

    X = model.means.detach().double().numpy()
    X = X[model.opacities.detach().numpy() > 0.05]   # what renders visibly
    inside = inside_moving_boxes(X, scene / "scene.json")
    v_in = swept_volume(scene / "scene.json")
    lo, hi = np.percentile(X, 2, axis=0), np.percentile(X, 98, axis=0)
    v_all = float(np.prod(hi - lo))
    n_in = int(inside.sum())
    return n_in, n_in / v_in, (len(X) - n_in) / (v_all - v_in)


def test_masked_training_leaves_the_swept_volume_empty(courtyard):
    torch.set_num_threads(1)
    scene, sfm = courtyard
    masked, frac = _train(scene, sfm, use_masks=True)
    control, _ = _train(scene, sfm, use_masks=False)
    assert 0.02 < frac < 0.3   # the movers are a real part of every frame
    n_in, d_in, d_rest = _densities(masked, scene)
    c_in, c_d_in, c_d_rest = _densities(control, scene)
    print(f"masked: {n_in} Gaussians in the swept volume, {d_in:.1f}/m^3 vs {d_rest:.1f}/m^3 "
          f"elsewhere; without masks: {c_in}, {c_d_in:.1f}/m^3 vs {c_d_rest:.1f}/m^3")
    assert d_in < 0.1 * d_rest
    assert c_in >= 10 * max(n_in, 1) and c_d_in > 0.5 * c_d_rest
