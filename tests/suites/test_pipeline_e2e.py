"""The whole pipeline, end to end, the way `make demo` runs it (small and fast settings):
synth -> run (every stage) -> export -> eval. The quality targets of each stage are tested in
its own tests and measured in bench/; here: it all runs, the export layout is complete and
the figures are sane."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
FAST = ["--set", "static.iterations=150", "--set", "dynamic.iterations=100"]


def dshgs(*args):
    r = subprocess.run([sys.executable, "-m", "dshgs.cli", *map(str, args)], capture_output=True, text=True,
                       timeout=900, cwd=REPO)
    assert r.returncode == 0, f"dshgs {' '.join(map(str, args))}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.mark.slow
def test_synth_run_export_eval(tmp_path):
    scene, art, out = tmp_path / "scene", tmp_path / "artifacts", tmp_path / "export"
    dshgs("synth", "courtyard", "--out", scene, "--frames", 16, "--size", "256x144")
    dshgs("run", scene, "--name", "e2e", "--artifacts", art, "--no-progress", *FAST)
    r = dshgs("run", scene, "--name", "e2e", "--artifacts", art, "--dry-run", *FAST)
    assert "would run" not in r.stdout, r.stdout  # a second run computes nothing
    dshgs("export", "e2e", "--out", out, "--artifacts", art)
    for item in ("masks", "background", "render", "cameras.json", "static.ply", "colmap/cameras.bin",
                 "colmap/images.bin", "colmap/points3D.bin", "summary.json", "report.html", "videos/input.mp4"):
        assert (out / item).exists(), item
    assert len(list((out / "masks").glob("*.png"))) == 16 and len(list((out / "render").glob("*.png"))) == 16
    header = (out / "static.ply").read_bytes()[:2000].decode("latin-1")
    assert "property float f_dc_0" in header and "property float rot_3" in header
    dshgs("eval", out, "--gt", scene, "--json", tmp_path / "eval.json")
    ev = json.loads((tmp_path / "eval.json").read_text())
    assert ev["pose"]["registered"] == 16 and ev["pose"]["rot_err_deg"] < 2.0
    assert ev["render"]["psnr"] > 18.0
    assert ev["masks"]["frames"] == 16 and 0.0 <= ev["masks"]["J"] <= 1.0
    assert ev["counts"]["static_gaussians"] > 0
