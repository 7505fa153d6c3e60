"""Stage 06's own building blocks (dynamic/): its params, the background loss, resuming from a
checkpoint, thinning the initial samples, the frozen static renders. The 4D Gaussians it
trains are tested in tests/gaussians4d/."""
from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from dshgs.gaussians4d.model import PARAM_NAMES
from dshgs.gaussians4d.render import render_static
from dshgs.gaussians4d.static_layer import StaticLayer
from dshgs.dynamic.train import DynamicConfig, background_loss

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[2]
K = torch.tensor([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
EYE = torch.eye(4)
W, H = 64, 48


def test_stage_params_match_config_and_module_import_is_light():
    spec = "import importlib.util, sys; s = importlib.util.spec_from_file_location('st', " \
           "'stages/06_dynamic/stage.py'); m = importlib.util.module_from_spec(s); " \
           "s.loader.exec_module(m); print('torch' in sys.modules, sorted(m.PARAMS) == sorted(m.PARAMS))"
    out = subprocess.run([sys.executable, "-c", spec], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[0] == "False", "stage.py must not import torch at module level"
    import importlib.util
    s = importlib.util.spec_from_file_location("st06", REPO / "stages/06_dynamic/stage.py")
    m = importlib.util.module_from_spec(s)
    s.loader.exec_module(m)
    cfg = asdict(DynamicConfig())
    assert m.PARAMS == cfg
    for k, v in m.PARAMS.items():  # the default's type is the schema: same types as the config
        assert type(v) is type(cfg[k]), k


def test_background_loss_is_minus_log_one_minus_alpha_outside_masks():
    a = torch.full((4, 5, 1), 0.5)
    a[0, 0, 0] = 1.0  # fully opaque outside the mask: clamped, finite
    mask = torch.zeros(4, 5, dtype=torch.bool)
    mask[2:, :] = True  # inside the mask: ignored
    a[2:, :] = 0.9
    a.requires_grad_(True)
    loss = background_loss(a, mask, 0.99)
    ref = (9 * -math.log(0.5) + -math.log(0.01)) / 10
    assert abs(float(loss.detach()) - ref) < 1e-6
    loss.backward()
    assert torch.isfinite(a.grad).all() and torch.all(a.grad[2:] == 0)
    assert float(background_loss(a, torch.ones(4, 5, dtype=torch.bool), 0.99).detach()) == 0.0


def _tiny_scene():
    from dshgs.dynamic.training_views import DynamicScene
    from dshgs.train.cameras import Normalization

    F, h, w = 4, 24, 32
    Kn = torch.tensor([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    g = torch.Generator().manual_seed(0)
    images = torch.rand(F, h, w, 3, generator=g) * 0.2
    masks = torch.zeros(F, h, w, dtype=torch.bool)
    for i in range(F):
        masks[i, 8:16, 6 + 3 * i:14 + 3 * i] = True
        images[i][masks[i]] = torch.tensor([0.9, 0.3, 0.1])
    wall = StaticLayer(torch.cat([torch.rand(400, 2, generator=g) * 4 - 2, torch.full((400, 1), 4.0)], 1),
                       torch.full((400, 3), math.log(0.08)), torch.tensor([[1.0, 0, 0, 0]]).repeat(400, 1),
                       torch.full((400,), 2.0), (torch.rand(400, 1, 3, generator=g) - 0.5))
    scene = DynamicScene(images, masks, torch.eye(4).repeat(F, 1, 1), torch.ones(F, dtype=torch.bool),
                         Kn, w, h, w, h, Kn.clone(), torch.linspace(0, 1, F),
                         Normalization(np.zeros(3), 1.0))
    return scene, wall


def test_significance_pruning_of_the_4d_layer_when_densification_ends():
    """prune_blend_share in 06: at refine_stop the least significant 4D Gaussians (blending
    weight over the training frames' slices) go, counted in the stats; the same run without
    it keeps them (the runs agree up to that step)."""
    import logging

    from dshgs.dynamic.train import train_dynamic

    torch.set_num_threads(1)
    scene, wall = _tiny_scene()
    base = dict(iterations=24, refine_start=5, refine_every=5, refine_stop=20, demote=False,
                init_points_per_frame=30, log_every=4)
    log = logging.getLogger("test")
    off = train_dynamic(scene, wall, DynamicConfig(**base), log)
    on = train_dynamic(scene, wall, DynamicConfig(**base, prune_blend_share=0.2), log)
    assert "significance_pruned" not in off.stats
    n = on.stats["significance_pruned"]
    assert n > 0
    # the never-visible pruning at the end may drop more in either run, never fewer in `on`
    assert len(on.model) <= len(off.model) - n + (off.stats["pruned_never_visible"] - on.stats["pruned_never_visible"])


@pytest.mark.parametrize("visible_adam", [False, True])
def test_training_resumes_from_a_checkpoint_to_the_same_model(tmp_path, visible_adam):
    """Kill a run after its checkpoint at step 10, resume it: the same model as a run that
    was never interrupted (one thread: the CPU path is deterministic), with either optimiser
    (VisibleAdam's moments go through densification, demotion and the checkpoint too)."""
    import logging

    from dshgs.pipeline.store import Checkpoint
    from dshgs.dynamic.train import train_dynamic

    scene, wall = _tiny_scene()
    cfg = DynamicConfig(iterations=24, refine_start=5, refine_every=5, refine_stop=20,
                        demote_at=0.5, init_points_per_frame=30, log_every=4, visible_adam=visible_adam)
    log = logging.getLogger("test")
    ref = train_dynamic(scene, wall, cfg, log)

    class Killed(Exception):
        pass

    def dies_after(n):
        def progress(it, total=None, desc=None):
            for k, x in enumerate(it):
                if k == n:
                    raise Killed
                yield x
        return progress

    ck = Checkpoint(tmp_path, every=10)  # mid-epoch (4 frames): the frame order must be restored
    with pytest.raises(Killed):
        train_dynamic(scene, wall, cfg, log, progress=dies_after(13), checkpoint=ck)
    assert ck.load()[1] == 10
    res = train_dynamic(scene, wall, cfg, log, checkpoint=ck)
    assert len(res.model) == len(ref.model) > 0
    for k in PARAM_NAMES:
        assert torch.allclose(res.model.params[k], ref.model.params[k], atol=1e-6), k
    assert res.curves["step"] == ref.curves["step"]
    assert np.allclose(res.curves["loss"], ref.curves["loss"], atol=1e-6)


def test_initial_samples_are_thinned_to_max_gaussians_with_their_velocities():
    import logging

    from dshgs.dynamic.train import _at_most

    n = 10
    pts = {"xyz": np.arange(3 * n, dtype=float).reshape(n, 3), "t": np.linspace(0, 1, n),
           "rgb": np.zeros((n, 3)), "depth": np.ones(n), "spacing": np.full(n, 0.1),
           "frame": np.arange(n), "component": np.arange(n)}
    vel = torch.arange(3 * n, dtype=torch.float32).reshape(n, 3)
    out, v = _at_most(pts, vel, 4, seed=0, log=logging.getLogger("t"))
    assert len(out["xyz"]) == 4 and v.shape == (4, 3)
    rows = (out["xyz"][:, 0] / 3).astype(int)  # which samples were kept
    assert np.array_equal(v[:, 0].numpy(), 3 * rows) and np.array_equal(out["frame"], rows)
    np.testing.assert_allclose(out["spacing"], 0.1 * math.sqrt(10 / 4))
    same, v2 = _at_most(pts, vel, 10, seed=0, log=logging.getLogger("t"))
    assert same is pts and v2 is vel


def test_static_renders_are_the_float_render_rounded_to_bytes():
    """06 keeps the frozen static render of every frame as uint8 (a quarter of float32 on a
    long clip): each value is the float composite over the background rounded, so it is
    within 0.5/255 of it, and static_frame gives it back as float32."""
    from dshgs.dynamic.training_views import DynamicScene
    from dshgs.dynamic.train import static_frame, static_renders
    from dshgs.train.cameras import Normalization

    g = torch.Generator().manual_seed(0)
    wall = StaticLayer(torch.cat([torch.rand(300, 2, generator=g) * 2 - 1, torch.full((300, 1), 3.0)], 1),
                       torch.full((300, 3), math.log(0.06)), torch.tensor([[1.0, 0, 0, 0]]).repeat(300, 1),
                       torch.full((300,), 1.0), (torch.rand(300, 1, 3, generator=g) - 0.5))
    F = 2
    scene = DynamicScene(torch.zeros(F, H, W, 3, dtype=torch.uint8), torch.zeros(F, H, W, dtype=torch.bool),
                         EYE.repeat(F, 1, 1), torch.ones(F, dtype=torch.bool), K, W, H, W, H, K.clone(),
                         torch.linspace(0, 1, F), Normalization(np.zeros(3), 1.0),
                         background=torch.tensor([0.2, 0.4, 0.6]))
    cols, depth = static_renders(wall, scene, "cpu")
    assert cols.dtype == torch.uint8 and cols.shape == (F, H, W, 3) and depth.shape == (F, H, W)
    r = render_static(wall, EYE, K, W, H, "cpu")
    ref = (r["color"] + (1 - r["alpha"]) * scene.background).clamp(0, 1)
    got = static_frame(cols, 1, "cpu")
    assert got.dtype == torch.float32
    assert float((got - ref).abs().max()) <= 0.5 / 255 + 1e-6
    assert float(r["alpha"].min()) < 0.5 < float(r["alpha"].max())  # wall and background both seen
    assert torch.allclose(depth[1], r["depth"].reshape(H, W))
    assert scene.image(0).dtype == torch.float32 and float(scene.image(0).max()) == 0.0
