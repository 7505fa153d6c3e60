"""Stage 04 when the frames do not form one scene: two unrelated synth clips back to back
give two models; the largest is kept and the other clip's frames are listed as missing."""
from __future__ import annotations


from dshgs import io, synth
from dshgs.stage import Context
from stage_module import stage_module


def test_two_disconnected_clips_keep_the_larger_model_and_list_the_rest(tmp_path):
    a = synth.generate("courtyard", tmp_path / "a", frames=8, size=(256, 144), seed=0, progress=False)
    b = synth.generate("courtyard", tmp_path / "b", frames=6, size=(256, 144), seed=7, progress=False)
    src = tmp_path / "source"
    (src / "frames").mkdir(parents=True)
    files = sorted((a / "frames").glob("*.png")) + sorted((b / "frames").glob("*.png"))
    for k, f in enumerate(files):
        (src / "frames" / f"{k:05d}.png").symlink_to(f)
    gt = io.read_json(a / "cameras.json")
    io.write_json(src / "camera.json", {"width": 256, "height": 144, "fps": 10, "K": gt["K"],
                                        "K_source": "source", "world_to_camera": None})
    stage = stage_module("04_sfm")
    counts = stage.run(Context(out=tmp_path / "out", inputs={"source": src}, params=dict(stage.PARAMS),
                               show_progress=False))
    reg = io.read_json(tmp_path / "out" / "registration.json")
    sizes = [m["registered"] for m in reg["models"]]
    assert sizes[0] == 8 and len(sizes) >= 2   # clip b forms model(s) of its own
    assert counts["registered"] == 8
    second = [f"frames/{k:05d}.png" for k in range(8, 14)]
    assert reg["missing"] == second
    assert any("frames only in the others" in w and "00008.png" in w and "00007.png" not in w
               for w in reg["warnings"])
    cams = io.read_json(tmp_path / "out" / "cameras.json")["frames"]
    # every frame gets a camera: the ones no model of clip a holds are marked interpolated
    assert [f["pose_source"] for f in cams] == ["sfm"] * 8 + ["interpolated"] * 6
    assert all(f["world_to_camera"] is not None for f in cams)
