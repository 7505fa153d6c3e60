"""Numerical hard cases end to end on tiny synthetic scenes: almost no texture, a very fast
object, an object filling half the frame, nothing moving, a fixed camera, motion blur.

Each case runs every stage of pipeline.yaml (training with tiny iterations) in-process.
Always asserted: every number written is finite (NPZ, NPY, EXR, JSON, PLY, checkpoints,
COLMAP models), the store is sound, and a run that stops does so with a one-line
DshgsError (never a wrapped unexpected exception). Asserted per case: the logs say what was
degenerate. Asserted where the pipeline should manage: it runs to completion (xfail with
the owner's reason where it does not yet)."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from reliability_helpers import PIPELINE, check_store, complete_artifacts, nonfinite

FRAMES = 6
SIZE = (64, 36)
# tiny training, applied only to the stages and params that exist in pipeline.yaml
TINY = {"05_static": {"iterations": 12, "checkpoint_every": 0, "densify_start": 4, "densify_every": 4,
                      "densify_until": 1.0, "densify_stop": 10, "eval_every": 6, "max_gaussians": 1500},
        "06_dynamic": {"iterations": 8, "refine_start": 1, "refine_every": 2, "refine_stop": 6,
                       "max_gaussians": 1000, "log_every": 4}}


class FlatTexture:
    """A texture of one colour, plus `amount` of the original texture's variation (so
    'almost' no texture: a few grey levels of pattern at most)."""

    def __init__(self, base, amount: float):
        self.base, self.amount = base, amount
        self.color = 0.5 * (base.color_a + base.color_b)

    def albedo(self, uv):
        flat = np.broadcast_to(self.color, (len(uv), 3))
        if self.amount == 0:
            return flat.copy()
        orig = self.base.albedo(uv)
        return flat + self.amount * (orig - orig.mean(axis=0, keepdims=True))

    def describe(self):
        return {"kind": "flat", "amount": self.amount}


def _slider(spec, centers, half=None, yaw=0.3):
    from dshgs.synth.geometry import yaw_pose

    box = spec.movers[0]
    half = np.asarray(half if half is not None else box.half, float)
    poses = np.stack([yaw_pose(np.array([x, y, half[2]]), yaw) for x, y in centers])
    return [dataclasses.replace(box, half=half, poses=poses)]


def build(case: str, frames: int = FRAMES, size: tuple[int, int] = SIZE):
    """(SceneSpec with `frames` frames of `size`, sub-frames averaged per frame for motion blur)."""
    from dshgs.synth import build_scene

    if case == "textureless":
        spec = build_scene("courtyard", frames=frames, size=size)
        swap = lambda o: dataclasses.replace(o, texture=FlatTexture(o.texture, 0.03))
        spec = dataclasses.replace(spec, planes=[swap(p) for p in spec.planes],
                                   static_boxes=[swap(b) for b in spec.static_boxes],
                                   movers=[swap(b) for b in spec.movers])
        return spec, 1
    if case == "fast_object":  # crosses the view in 6 frames: ~1/4 of the width per frame
        spec = build_scene("tripod", frames=frames, size=size)
        xs = -4.0 + (1.3 * np.arange(frames)) % 7.8  # 1.3 m a frame, wrapping round after 6
        return dataclasses.replace(spec, movers=_slider(spec, [(x, 0.5) for x in xs])), 1
    if case == "half_frame":  # a big box 3 m in front of the camera, drifting sideways
        spec = build_scene("tripod", frames=frames, size=size)
        xs = np.linspace(-1.3, -0.2, frames)
        return dataclasses.replace(spec, movers=_slider(spec, [(x, -3.0) for x in xs], half=(1.1, 0.6, 1.2),
                                                        yaw=0.0)), 1
    if case == "still":
        return build_scene("still", frames=frames, size=size), 1
    if case == "tripod":
        return build_scene("tripod", frames=frames, size=size), 1
    if case == "motion_blur":  # each frame the mean of 5 instants spread over the frame interval
        return build_scene("courtyard", frames=frames * 5, size=size), 5
    raise KeyError(case)


def write_scene(case: str, out: Path, frames: int = FRAMES, size: tuple[int, int] = SIZE) -> dict:
    """Render `case` into the scene layout (frames/, masks/ GT, cameras.json); returns facts
    about it (GT dynamic fraction per frame)."""
    from dshgs.synth import render_frame

    spec, sub = build(case, frames, size)
    (out / "frames").mkdir(parents=True)
    (out / "masks").mkdir()
    fractions, records = [], []
    for i in range(frames):
        rs = [render_frame(spec, i * sub + j, samples_per_side=1) for j in range(sub)]
        rgb = np.mean([r.rgb for r in rs], axis=0)
        mask = np.any([r.mask for r in rs], axis=0)
        cv2.imwrite(str(out / "frames" / f"{i:05d}.png"),
                    np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)[:, :, ::-1])
        cv2.imwrite(str(out / "masks" / f"{i:05d}.png"), mask.astype(np.uint8) * 255)
        fractions.append(float(mask.mean()))
        records.append({"file": f"frames/{i:05d}.png", "world_to_camera": spec.world_to_camera[i * sub].tolist()})
    (out / "cameras.json").write_text(json.dumps({"width": size[0], "height": size[1], "fps": 10.0,
                                                   "K": spec.K.tolist(), "frames": records}))
    return {"dynamic_fraction": fractions}


def tiny_sets(pipe) -> list[str]:
    return [f"{stage}.{k}={v}" for stage, kv in TINY.items() if stage in pipe.stages
            for k, v in kv.items() if k in pipe.stages[stage].module.params]


CASES = ["textureless", "fast_object", "half_frame", "still", "tripod", "motion_blur"]


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """Each case once: {case: {"error", "stage", "art", "facts", "logs"}}."""
    import torch

    from dshgs.errors import DshgsError
    from dshgs.pipeline import Store, execute, load_pipeline, plan

    torch.set_num_threads(1)  # deterministic training (conftest), and faster on a loaded machine
    pipe = load_pipeline(PIPELINE)
    out = {}
    for case in CASES:
        root = tmp_path_factory.mktemp(case)
        facts = write_scene(case, root / "scene")
        store = Store(root / "art")
        p, src = plan(pipe, str(root / "scene"), store, name=case, sets=tiny_sets(pipe))
        error = None
        try:
            execute(p, src, store, progress=False)
        except DshgsError as e:
            error = str(e)
        logs = {}
        ds = root / "art" / case
        for d in sorted(ds.glob("*/*/log.txt")) + sorted(ds.glob("*/.work-*/log.txt")):
            logs.setdefault(d.parent.parent.name, "")
            logs[d.parent.parent.name] += d.read_text()
        failed = next((s.name for s in p.steps if not s.cached), None) if error else None
        out[case] = {"error": error, "stage": failed, "art": root / "art", "facts": facts, "logs": logs,
                     "pipeline_stages": list(pipe.stages),
                     "repro": f"pytest tests/suites/test_hard_cases.py -k {case}  (scene: build('{case}') in "
                              f"tests/suites/test_hard_cases.py, {FRAMES} frames {SIZE[0]}x{SIZE[1]}, "
                              f"--set {' --set '.join(tiny_sets(pipe))})"}
        print(f"hard case {case}: {'completed' if error is None else 'stopped in ' + str(failed) + ': ' + error}")
    return out


def test_the_cases_are_what_they_say(results):
    f = {c: results[c]["facts"]["dynamic_fraction"] for c in CASES}
    assert max(f["still"]) == 0.0
    assert min(f["half_frame"]) > 0.3, f["half_frame"]  # about half the frame is the moving object
    assert 0 < max(f["fast_object"]) < 0.2 and max(f["tripod"]) > 0


@pytest.mark.parametrize("case", CASES)
def test_every_number_written_is_finite_and_the_store_sound(results, case):
    r = results[case]
    assert nonfinite(r["art"]) == [], (case, r["repro"])
    assert check_store(r["art"]) == []


@pytest.mark.parametrize("case", CASES)
def test_a_stop_is_a_clear_one_line_error(results, case):
    """Stopping on a degenerate input is allowed; a crash is not: a wrapped unexpected
    exception reads '<stage> failed: <ExceptionType>: ...'."""
    err = results[case]["error"]
    if err is None:
        return
    assert "\n" not in err, err
    assert " failed: " not in err, f"{case}: an unexpected exception in {results[case]['stage']}: {err}\n" \
                                    f"repro: {results[case]['repro']}"


# what each case's logs must say (stage, a phrase), where that stage ran
DEGENERATE_SAYS = {
    "tripod": [("03_classify", "degenerate camera motion"), ("04_sfm", "camera does not move")],
    "fast_object": [("04_sfm", "camera does not move")],
    "still": [("03_classify", "0 dynamic"), ("06_dynamic", "no dynamic pixel")],
    "textureless": [("04_sfm", "20+ matches")],
    "motion_blur": [("04_sfm", "20+ matches")],
}


@pytest.mark.parametrize("case", sorted(DEGENERATE_SAYS))
def test_the_logs_say_what_was_degenerate(results, case):
    r = results[case]
    ran = [(stage, phrase) for stage, phrase in DEGENERATE_SAYS[case] if stage in r["logs"]]
    assert ran or r["error"], f"{case}: none of {DEGENERATE_SAYS[case]} ran"
    for stage, phrase in ran:
        assert phrase.lower() in r["logs"][stage].lower(), (case, stage, phrase, r["logs"][stage][-800:])


# per case: "complete" (must run every stage), "either" (a clear stop is as right as finishing),
# or the reason it does not complete yet (xfail, strict: a fix turns it red until EXPECTED says so)
EXPECTED = {
    "tripod": "complete",
    "fast_object": "complete",
    "textureless": "either",  # almost no texture: nothing for SfM to register; a clear stop is right
    "half_frame": "at 64x36: 03_classify calls the box over half the frame static (0 dynamic of 21) and 04_sfm "
                  "stops with 'camera motion unknown: only 0 frame pairs have 20+ matches' instead of finding "
                  "the fixed camera (at 256x144 it completes, as 'rotation'); owners: classify, sfm",
    "still": "at 64x36 04_sfm finds no frame pair with 20+ matches and registers 0/6 frames (it completes at "
             "256x144 x 24 frames: bench/results/reliability_hard_cases.json); owner: sfm",
    "motion_blur": "at 64x36 04_sfm registers 0/6 frames (it completes at 256x144 x 24 frames); owner: sfm",
}


@pytest.mark.parametrize("case", CASES)
def test_runs_to_completion(results, case, request):
    want = EXPECTED[case]
    r = results[case]
    if want == "either" and r["error"]:
        return  # test_a_stop_is_a_clear_one_line_error holds it to the one-line rule
    if want not in ("complete", "either"):
        # strict: the day the case completes, this fails and EXPECTED must say "complete"
        request.applymarker(pytest.mark.xfail(strict=True, reason=want))
    assert r["error"] is None, f"{case} stopped in {r['stage']}: {r['error']}\nrepro: {r['repro']}"
    stages = {k[1] for k in complete_artifacts(r["art"])}
    assert stages == {"00_source", *r["pipeline_stages"]}, stages


def test_the_finite_check_can_fail(tmp_path):
    """nonfinite() finds a NaN in each format it reads."""
    import torch

    from dshgs import io

    nan = np.array([1.0, np.nan], np.float32)
    np.savez(tmp_path / "a.npz", x=nan)
    np.save(tmp_path / "b.npy", nan)
    io.write_exr(tmp_path / "c.exr", {"Z": np.full((2, 2), np.inf, np.float32)})
    (tmp_path / "d.json").write_text('{"x": NaN}')
    torch.save({"w": torch.tensor([0.0, float("inf")])}, tmp_path / "e.pt")
    verts = np.array([(0.0, 1.0, np.nan)], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    (tmp_path / "f.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n"
                                     b"property float y\nproperty float z\nend_header\n" + verts.tobytes())
    found = nonfinite(tmp_path)
    assert sorted(x.split(":")[0].split("[")[0].split(".")[0] for x in found) == ["a", "b", "c", "d", "e", "f"], found
