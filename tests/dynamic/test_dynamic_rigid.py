"""Stage 06's rigid movers on the synth `rigidbox` scene (issue 45): the cart, which 04 found
rigid (here: its ground-truth track in rigid.json, tests/rigid_testscene.py), is drawn as 3D
Gaussians on its pose track; the deforming blob stays 4D. Compared with the same run with the
rigid layer off (all 4D), on the cart's own pixels; and with a perturbed track, refined
against the track held fixed. Measured at 160x90 / 1200 steps: bench/results/rigid.md."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from dshgs import io
from dshgs.export.splats import world_npz
from dshgs.gaussians4d.model import Gaussians4D
from dshgs.gaussians4d.render import slice_with_rigid
from dshgs.gaussians4d.rigid import RigidLayer
from dshgs.stage import Context
from dshgs.synth.matches import instance_maps, mover_ids

from rigid_testscene import make_rigid_inputs
from stage_module import stage_module

torch.set_num_threads(1)
STEPS = {"iterations": 1000, "refine_stop": 750}


def _run(inputs: dict, out: Path, **params) -> dict:
    st = stage_module("06_dynamic")
    p = dict(st.PARAMS)
    p.update(STEPS, rigid=True)  # off by default (06 README): these runs turn it on ...
    p.update(params)             # ... and the all-4D one off again
    out.mkdir(parents=True)
    st.run(Context(out=out, inputs={k: inputs[k] for k in st.INPUTS}, params=p,
                   log=logging.getLogger("test06rigid"), show_progress=False))
    return io.read_json(out / "metrics.json")


def _psnr_on(out: Path, inputs: dict, oid: int) -> float:
    ids = instance_maps(inputs["spec"])
    se = n = 0.0
    for f, path in enumerate(sorted((Path(inputs["source"]) / "frames").glob("*.png"))):
        m = ids[f] == oid
        gt = io.read_image(path).astype(np.float64) / 255
        r = io.read_image(out / "render" / f"{f:05d}.png").astype(np.float64) / 255
        se, n = se + float(((r - gt) ** 2)[m].sum()), n + 3 * m.sum()
    return 10 * np.log10(n / se)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("rigid")
    exact = make_rigid_inputs(root / "exact", frames=10, size=(128, 72))
    bent = make_rigid_inputs(root / "bent", frames=10, size=(128, 72), rot_deg=3.0, trans=0.08)
    out = {"inputs": exact, "bent_inputs": bent}
    out["rigid"] = (root / "o-rigid", _run(exact, root / "o-rigid"))
    out["all4d"] = (root / "o-4d", _run(exact, root / "o-4d", rigid=False))
    out["bent"] = (root / "o-bent", _run(bent, root / "o-bent"))
    out["bent_fixed"] = (root / "o-bent-fixed", _run(bent, root / "o-bent-fixed", rigid_lr_rot=0.0,
                                                      rigid_lr_trans=0.0))
    return out


def test_the_cart_is_drawn_by_the_rigid_layer_and_the_blob_by_4d(runs):
    inputs = runs["inputs"]
    cart, blob = mover_ids(inputs["spec"])[:2]
    out, m = runs["rigid"]
    _, m4 = runs["all4d"]
    assert [o["object_id"] for o in m["rigid"]["objects"]] == [cart]
    assert m["rigid"]["objects"][0]["frames_posed"] == 10 and m["rigid"]["gaussians"] > 500
    # the blob is left to the 4D layer, which is now smaller than the all-4D one
    assert 0 < m["dynamic_gaussians"] < 0.8 * m4["dynamic_gaussians"]
    assert m4["rigid"]["objects"] == [] and m4["dynamic_parameters"]["rigid"] == 0
    # the cart drawn at fewer dynamic parameters, near the all-4D layer. Measured: here (128x72,
    # 10 frames, 1000 steps) 32.2-32.7 against 33.7-33.8 dB (runs on two machines: the layer
    # needs resolution and steps); at 160x90, 12 frames, 1200 steps 33.3 against 32.2
    # (bench/results/rigid.md). A wrong pose convention or a lost object draws it under 26 dB.
    p_rigid, p_4d = _psnr_on(out, inputs, cart), _psnr_on(runs["all4d"][0], inputs, cart)
    assert p_rigid >= 30.0 and p_rigid >= p_4d - 2.5, (p_rigid, p_4d)
    assert m["dynamic_parameters"]["total"] < m4["dynamic_parameters"]["total"], (m["dynamic_parameters"],
                                                                                   m4["dynamic_parameters"])
    assert _psnr_on(out, inputs, blob) >= 30.0


def test_the_pose_track_is_refined_with_the_gaussians(runs):
    """A track 3 deg / 8 cm off per frame: held fixed the cart smears; refined, it is drawn
    about as well as from the exact track (160x90: 27.8 fixed, 32.4 refined, 33.2 exact)."""
    inputs = runs["bent_inputs"]
    cart = mover_ids(inputs["spec"])[0]
    refined = _psnr_on(runs["bent"][0], inputs, cart)
    fixed = _psnr_on(runs["bent_fixed"][0], inputs, cart)
    exact = _psnr_on(runs["rigid"][0], runs["inputs"], cart)
    assert refined >= fixed + 2.0, (refined, fixed)
    assert refined >= exact - 1.5, (refined, exact)
    assert runs["bent"][1]["rigid"]["objects"][0]["pose_correction_max_deg"] > 0.5
    assert runs["bent_fixed"][1]["rigid"]["objects"][0]["pose_correction_max_deg"] == 0.0


def test_the_rigid_section_is_written_and_exported_in_world_units(runs):
    out, m = runs["rigid"]
    d = io.read_npz(out / "dynamic.npz")
    n = m["rigid"]["gaussians"]
    assert d["rigid_means"].shape == (n, 3) and d["rigid_quats"].shape == (n, 4)
    assert d["rigid_sh"].shape == (n, 4, 3) and d["rigid_dc_time"].shape == (n, 2, 3)
    assert d["rigid_object_to_world"].shape == (1, 10, 4, 4) and d["rigid_present"].all()
    # the exported file draws the same Gaussians in world units at every frame, and between
    w = world_npz(out / "dynamic.npz", fps=10.0)
    norm_model, world_model = Gaussians4D.from_npz(d), Gaussians4D.from_npz(w)
    c, s = torch.as_tensor(d["norm_center"]).float(), float(d["norm_scale"])
    for t in (0.0, 0.37, 1.0):
        a, b = slice_with_rigid(norm_model, t), slice_with_rigid(world_model, t)
        assert a["means"].shape == b["means"].shape
        assert torch.allclose(a["means"] / s + c, b["means"], atol=2e-3)
        assert torch.allclose(a["covars"] / s ** 2, b["covars"], atol=1e-5)
    assert RigidLayer.from_npz(w, 10).n_objects == 1
    # the written render is Eq. 7 of the written layers, the rigid movers included
    bg = io.read_image(out / "background" / "00004.png").astype(np.float64) / 255
    fg = io.read_rgba(out / "foreground" / "00004.png").astype(np.float64) / 255
    r = io.read_image(out / "render" / "00004.png").astype(np.float64) / 255
    eq7 = fg[..., :3] * fg[..., 3:] + (1 - fg[..., 3:]) * bg
    assert np.abs(eq7 - r).max() <= 3 / 255


def test_frames_without_the_objects_pose_leave_its_pixels_to_the_4d_layer(tmp_path):
    from dshgs import artifacts
    from dshgs.dynamic.rigid_init import object_labels, poses_normalised, read_rigid
    from dshgs.dynamic.training_views import load_scene

    inputs = make_rigid_inputs(tmp_path, frames=5, size=(64, 36), finetune_iters=0)
    rj = io.read_json(inputs["04_sfm"] / "rigid.json")
    rj["objects"][0]["object_to_world"][0] = None  # before its first fit
    io.write_json(inputs["04_sfm"] / "rigid.json", rj)
    scene = load_scene(artifacts.frames(inputs["source"]), inputs["03_classify"] / "masks", inputs["04_sfm"])
    objects = read_rigid(inputs["04_sfm"])
    labels = object_labels(objects, artifacts.read_id_maps(inputs["01_sam2"]), scene,
                           poses_normalised(objects, scene)[1])
    cart = instance_maps(inputs["spec"])
    assert not (labels[0] > 0).any() and (cart[0] == objects[0]["object_id"]).any()
    assert all((labels[f] == 1).any() for f in range(1, 5))
