"""Stage 05 excludes the dynamic pixels.

1. Exactly: replacing every masked pixel of every frame by noise changes nothing, not one
   bit of the trained model (loss, gradients and densification see static pixels only).
2. In 3D: on a synth courtyard (two moving boxes), the static model trained with the
   dynamic masks leaves the volume the boxes sweep (almost) empty; trained on the same
   frames without masks, it puts Gaussians there.
"""
import numpy as np
import pytest
import torch

from dshgs import io

W, H, FRAMES = 96, 54, 16
ITERS = 240


@pytest.fixture(scope="module")
def courtyard(tmp_path_factory):
    from dshgs import synth
    from dshgs.synth.oracle import sfm_from_scene

    root = tmp_path_factory.mktemp("courtyard")
    scene = synth.generate("courtyard", root / "scene", frames=FRAMES, size=(W, H), seed=0)
    # a real 04_sfm extracts features outside the dynamic masks: no points on the movers
    sfm = sfm_from_scene(scene, root / "04", n_points=6000, seed=0, static_only=True)
    # Every pixel the movers change: the boxes and their shadows. With the object masks
    # alone the static model still chases the moving shadows with a few Gaussians just
    # above the ground (the paper leaves shadows to the dynamic part and a retraining).
    changed = root / "changed"
    for f in sorted((scene / "masks").glob("*.png")):
        io.write_mask(changed / f.name, io.read_mask(f) | io.read_mask(scene / "shadows" / f.name))
    return scene, sfm, changed


def _data(scene, sfm, mask_dir, size=(W, H), frames=FRAMES, images=None):
    from dshgs.train.cameras import load_cameras, read_normalization
    from dshgs.artifacts import read_points
    from dshgs.train.inputs import load_frames, static_weights
    from dshgs.static.train import TrainData
    from dshgs.train.holdout import split_holdout

    norm = read_normalization(sfm / "normalization.json")
    paths = sorted((scene / "frames").glob("*.png"))[:frames]
    cams = load_cameras(sfm / "cameras.json", norm, FRAMES)
    cams.frame_ids = cams.frame_ids[:frames]
    cams.viewmats, cams.Ks = cams.viewmats[:frames], cams.Ks[:frames]
    cams = cams.at_size(*size)
    if images is None:
        images = load_frames(paths, cams.frame_ids, *size)
    weights, frac = static_weights(mask_dir, cams.frame_ids, (W, H), *size, dilate_px=1)
    train, _ = split_holdout(cams.frame_ids, 0)
    xyz, rgb = read_points(sfm / "sparse")
    return TrainData(images, weights.bool(), cams, train, []), norm, norm.apply(xyz), rgb, frac


def test_masked_pixels_have_no_influence_on_the_model(courtyard):
    from dshgs.static.config import StaticConfig
    from dshgs.static.train import train_static

    torch.set_num_threads(1)
    scene, sfm, _ = courtyard
    data, _, xyz, rgb, _ = _data(scene, sfm, scene / "masks", size=(W, H), frames=8)
    noisy = data.images.clone()
    hidden = ~data.weights
    g = torch.Generator().manual_seed(0)
    noise = torch.randint(0, 256, noisy.shape, generator=g, dtype=torch.uint8)
    noisy[hidden] = noise[hidden]
    assert int(hidden.sum()) > 1000
    cfg = StaticConfig(iterations=40, densify_start=10, densify_every=10, densify_until=1.0, densify_stop=35,
                      densify_grad=1e-4, sh_degree=0, seed=0, eval_every=0)
    a = train_static(data, xyz, rgb, cfg).model
    b = train_static(type(data)(noisy, data.weights, data.cams, data.train, []), xyz, rgb, cfg).model
    assert len(a) == len(b) > len(xyz)   # densification ran, and identically
    for k in a.params:
        assert torch.equal(a.params[k], b.params[k]), k
    # the same noise on static pixels does change the model (the check can fail)
    shown = data.weights.clone()
    shown[:, : H // 2] = False
    noisy2 = data.images.clone()
    noisy2[shown] = noise[shown]
    c = train_static(type(data)(noisy2, data.weights, data.cams, data.train, []), xyz, rgb, cfg).model
    assert len(c) != len(a) or not torch.equal(c.means, a.means)


def _train(scene, sfm, mask_dir):
    from dshgs.static.outputs import world_model
    from dshgs.static.config import StaticConfig
    from dshgs.static.train import train_static

    data, norm, xyz, rgb, frac = _data(scene, sfm, mask_dir)
    cfg = StaticConfig(iterations=ITERS, densify_start=60, densify_every=60, densify_until=1.0, densify_stop=200,
                      sh_degree=0, max_gaussians=40000, seed=0, eval_every=0,
                      pose_opt=False)  # exact cameras (oracle SfM): what is measured is the masks alone
    return world_model(train_static(data, xyz, rgb, cfg).model, norm), float(np.mean(frac))


def swept_volume_stats(model, scene) -> dict:
    """Gaussians inside the movers' swept volume (box poses shrunk to 85 %, so the ground
    under them does not count) against the rest of the scene's bounding box (2-98 %)."""
    from dshgs.synth.oracle import inside_moving_boxes, swept_volume

    X = model.means.detach().double().numpy()
    visible = model.opacities.detach().numpy() > 0.05
    inside = inside_moving_boxes(X, scene / "scene.json")
    v_in = swept_volume(scene / "scene.json")
    lo, hi = np.percentile(X, 2, axis=0), np.percentile(X, 98, axis=0)
    v_all = float(np.prod(hi - lo))
    n_vis_in = int((inside & visible).sum())
    return {"inside": int(inside.sum()), "inside_visible": n_vis_in,
            "inside_above_0.3m": int((inside & (X[:, 2] > 0.3)).sum()),
            "density_inside": n_vis_in / v_in,
            "density_rest": int((~inside & visible).sum()) / (v_all - v_in),
            "swept_m3": v_in, "total": len(X)}


def test_masked_training_leaves_the_swept_volume_empty(courtyard):
    torch.set_num_threads(1)
    scene, sfm, changed = courtyard
    masked, frac = _train(scene, sfm, changed)
    control, _ = _train(scene, sfm, None)
    assert 0.05 < frac < 0.3   # the movers are a real part of every frame
    m, c = swept_volume_stats(masked, scene), swept_volume_stats(control, scene)
    print(f"\nmasked:  {m}\ncontrol: {c}")
    # measured: masked 30 inside (24 visible, 2.6/m^3 vs 7.5/m^3 elsewhere, 1 above 0.3 m);
    # without masks 105 inside (57 visible, 6.1/m^3 vs 7.5/m^3, 15 above 0.3 m)
    assert m["density_inside"] < 0.5 * m["density_rest"]
    assert m["inside"] <= 0.4 * c["inside"]
    assert m["inside_above_0.3m"] <= 3 and c["inside_above_0.3m"] >= 8
    assert c["density_inside"] > 0.6 * c["density_rest"]
