"""Stage 05 resumes: a run killed after a checkpoint and started again ends where an
uninterrupted run ends (bit for bit on one thread), densification state included."""
import numpy as np
import pytest
import torch

from dshgs.pipeline.store import Checkpoint
from stage_module import stage_module

W, H, FRAMES = 64, 36, 12


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    from dshgs import synth
    from dshgs.train.cameras import load_cameras, read_normalization
    from dshgs.artifacts import read_points
    from dshgs.train.inputs import load_frames, static_weights
    from dshgs.synth.oracle import sfm_from_scene
    from dshgs.static.train import TrainData
    from dshgs.train.holdout import split_holdout

    root = tmp_path_factory.mktemp("resume")
    scene = synth.generate("courtyard", root / "scene", frames=FRAMES, size=(W, H), seed=1)
    sfm = sfm_from_scene(scene, root / "04", n_points=1500, seed=0)
    norm = read_normalization(sfm / "normalization.json")
    frames = sorted((scene / "frames").glob("*.png"))
    cams = load_cameras(sfm / "cameras.json", norm, FRAMES)
    images = load_frames(frames, cams.frame_ids, W, H)
    weights, _ = static_weights(scene / "masks", cams.frame_ids, (W, H), W, H, 1)
    train, hold = split_holdout(cams.frame_ids, 8)
    xyz, rgb = read_points(sfm / "sparse")
    return TrainData(images, weights.bool(), cams, train, hold), norm.apply(xyz), rgb


def _cfg():
    from dshgs.static.config import StaticConfig

    # densify at 40, 60, 80 and reset opacities at 70: the checkpoint at 50 must carry the
    # gradient statistics, the Adam moments and the RNG that splits draw from.
    return StaticConfig(iterations=100, densify_start=20, densify_until=1.0, densify_stop=90, densify_every=20,
                       densify_grad=1e-4, opacity_reset_every=70, sh_degree=1,
                       sh_increase_every=30, eval_every=50, seed=3)


def test_resumed_run_matches_uninterrupted(small, tmp_path):
    from dshgs.static.train import train_static

    torch.set_num_threads(1)
    data, xyz, rgb = small
    full = train_static(data, xyz, rgb, _cfg())

    ck = Checkpoint(tmp_path / "work", every=25)
    part = train_static(data, xyz, rgb, _cfg(), checkpoint=ck, stop_after=62)  # "killed" at 62
    assert part.steps == 62 and ck.load()[1] == 50
    resumed = train_static(data, xyz, rgb, _cfg(), checkpoint=Checkpoint(tmp_path / "work", every=25))
    assert resumed.resumed_from == 50 and resumed.steps == 100

    a, b = full.model.params, resumed.model.params
    assert len(full.model) == len(resumed.model) != 1500   # densification happened
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert full.curves["loss"] == resumed.curves["loss"]
    assert full.curves["eval_psnr"] == resumed.curves["eval_psnr"]
    # the wall clock continues across the restart instead of starting from zero
    assert resumed.curves["wall"][-1] > resumed.curves["wall"][49] > 0


def test_same_seed_same_model_other_seed_differs(small):
    from dshgs.static.config import StaticConfig
    from dshgs.static.train import train_static

    torch.set_num_threads(1)
    data, xyz, rgb = small
    cfg = dict(iterations=30, densify_start=10, densify_every=10, densify_until=1.0, densify_stop=25, densify_grad=1e-4)
    a = train_static(data, xyz, rgb, StaticConfig(**cfg, seed=0)).model
    b = train_static(data, xyz, rgb, StaticConfig(**cfg, seed=0)).model
    c = train_static(data, xyz, rgb, StaticConfig(**cfg, seed=1)).model
    assert len(a) == len(b) and torch.equal(a.means, b.means)
    assert len(a) != len(c) or not torch.equal(a.means, c.means)


def test_frame_order_is_a_permutation_per_epoch():
    from dshgs.static.train import frame_at

    train = [1, 2, 3, 5, 6, 7]
    for epoch in range(3):
        seen = [frame_at(epoch * 6 + k, train, seed=0) for k in range(6)]
        assert sorted(seen) == train
    assert [frame_at(k, train, 0) for k in range(12)] != [frame_at(k, train, 1) for k in range(12)]
    assert np.std([frame_at(k, train, 0) for k in range(6)]) > 0


class _Killed(Exception):
    pass


def test_stage_killed_and_rerun_reaches_the_same_metrics(tmp_path):
    """Through the stage and the runner's Checkpoint: kill during training, run again."""
    import json

    from dshgs.stage import Context
    from dshgs.synth.oracle import masks_from_scene, sfm_from_scene, source_from_scene

    from dshgs import synth
    torch.set_num_threads(1)
    stage = stage_module("05_static")
    scene = synth.generate("courtyard", tmp_path / "scene", frames=10, size=(W, H), seed=2)
    inputs = {"source": source_from_scene(scene, tmp_path / "src"),
              "03_classify": masks_from_scene(scene, tmp_path / "03"),
              "04_sfm": sfm_from_scene(scene, tmp_path / "04", n_points=1000)}
    params = dict(stage.PARAMS, iterations=80, densify_start=20, densify_every=20,
                  densify_until=1.0, densify_stop=70, checkpoint_every=30, eval_every=40, sh_degree=0)

    class Killable(Context):
        kill_at = None

        def progress(self, iterable, total=None, desc=None):
            for n, x in enumerate(iterable):
                if desc == "05_static" and self.kill_at is not None and n == self.kill_at:
                    raise _Killed
                yield x

    def ctx(out, kill_at=None):
        c = Killable(out=out, inputs=inputs, params=params, show_progress=False,
                     checkpoint=Checkpoint(out, every=params["checkpoint_every"]))
        c.kill_at = kill_at
        out.mkdir(exist_ok=True)
        return c

    ref = stage.run(ctx(tmp_path / "a"))
    with pytest.raises(_Killed):
        stage.run(ctx(tmp_path / "b", kill_at=45))   # dies at step 45, checkpoint at 30
    again = stage.run(ctx(tmp_path / "b"))
    ma = json.loads((tmp_path / "a" / "metrics.json").read_text())
    mb = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert mb["resumed_from"] == 30 and ma["resumed_from"] is None
    assert ref == again
    for k in ("train", "holdout", "gaussians", "steps"):
        assert ma[k] == mb[k], k
    assert [f["psnr"] for f in ma["frames"]] == [f["psnr"] for f in mb["frames"]]
