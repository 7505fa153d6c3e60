"""The --web viewer on a real export: folder size against static.ply + dynamic.npz, the
view at every input camera against the export's render/ (PSNR, same size), the frame
rate in headless chromium on software GL (SwiftShader), and the SPZ round trip of
static.ply -> bench/results/web_viewer.json.

    .venv/bin/python bench/eval_web_viewer.py [--export DIR]

Without --export it builds the demo (`make demo`'s synth + run + export) in a temporary
folder first (a few minutes on 2 cores)."""
from __future__ import annotations

import argparse
import base64
import datetime as dt
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "lib"))
sys.path.insert(0, str(ROOT / "tests"))
BENCH_TIMEOUT_S = 1800


def build_demo(work: Path) -> Path:
    dshgs = [sys.executable, "-m", "dshgs.cli"]
    sets = ["--set", "static.iterations=600", "--set", "static.densify_until=1", "--set", "dynamic.iterations=500"]
    for cmd in (["synth", "courtyard", "--out", str(work / "scene"), "--frames", "16", "--size", "256x144"],
                ["run", str(work / "scene"), "--name", "demo", "--artifacts", str(work / "art"), *sets],
                ["export", "demo", "--out", str(work / "out"), "--artifacts", str(work / "art")]):
        subprocess.run(dshgs + cmd, check=True, cwd=ROOT)
    return work / "out"


def psnr(a, b) -> float:
    mse = ((a.astype(np.float64) - b) ** 2).mean()
    return float(10 * np.log10(255 ** 2 / max(mse, 1e-12)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--export", type=Path, help="an export folder (dshgs export ... --out DIR)")
    args = ap.parse_args()
    from dshgs.export import spz, web
    from dshgs.export.splats import read_ply_layer
    from headless_browser import devtools_page

    tmp = Path(tempfile.mkdtemp(prefix="dshgs-web-bench-"))
    exp = args.export or build_demo(tmp)
    info = web.write_web(exp, tmp / "web")
    sources = sum((exp / n).stat().st_size for n in ("static.ply", "dynamic.npz") if (exp / n).is_file())
    scene = web.scene_dict(exp)[0]
    n_frames = (scene["dynamic"] or {}).get("n_frames", len(scene["cameras"]))
    per_frame, fps = [], None
    with devtools_page(tmp / "profile") as page:
        page.call("Page.navigate", url=(tmp / "web" / "index.html").resolve().as_uri())
        end = time.monotonic() + 120
        while not page.js("document.body.dataset.ready || document.body.dataset.error || ''"):
            assert time.monotonic() < end, "the viewer did not load"
            time.sleep(0.2)
        assert not page.js("document.body.dataset.error || ''"), page.js("document.body.dataset.error")
        for k, cam in enumerate(scene["cameras"]):
            ref = cv2.imread(str(exp / "render" / f"{cam['name']}.png"), cv2.IMREAD_COLOR)
            if ref is None:
                continue
            t = cam["frame"] / max(n_frames - 1, 1)
            url = page.js(f"window.dshgsViewer.show({t}, {k})")
            img = cv2.imdecode(np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
            per_frame.append(psnr(img, ref))
        fps = page.js("window.dshgsViewer.bench(20)")
    static = read_ply_layer(exp / "static.ply")
    back = spz.decode(spz.encode(*(x.numpy() for x in (static.means, static.log_scales, static.quats,
                                                        static.opacity_logits, static.sh))))
    q = static.quats.numpy() / np.linalg.norm(static.quats.numpy(), axis=1, keepdims=True)
    spz_err = {"position_max": float(np.abs(back["means"] - static.means.numpy()).max()),
               "log_scale_max": float(np.abs(back["log_scales"] - static.log_scales.numpy()).max()),
               "alpha_max": float(np.abs(1 / (1 + np.exp(-back["opacity_logits"])) - static.opacities.numpy()).max()),
               "sh_dc_max": float(np.abs(back["sh"][:, 0] - static.sh[:, 0].numpy()).max()),
               "sh_rest_max": float(np.abs(back["sh"][:, 1:] - static.sh[:, 1:].numpy()).max()) if static.sh.shape[1] > 1 else 0.0,
               "quat_min_abs_dot": float(np.abs((back["quats"] * q).sum(1)).min())}
    res = {"date": dt.datetime.now().isoformat(timespec="seconds"), "export": str(exp),
           "web_bytes": info["bytes"], "static_ply_plus_dynamic_npz_bytes": sources,
           "ratio": info["bytes"] / max(sources, 1), "static_gaussians": info["static"],
           "dynamic_gaussians": info["dynamic"], "psnr_vs_render": per_frame,
           "psnr_min": min(per_frame) if per_frame else None,
           "psnr_mean": float(np.mean(per_frame)) if per_frame else None,
           "fps_software_gl": fps, "size": [scene["width"], scene["height"]], "spz_round_trip": spz_err,
           "table_rows": [{"stage": "export", "backend": "web (WebGL2, SwiftShader)", "case": "demo courtyard",
                           "metric": "PSNR vs render/ (min over frames)", "value": min(per_frame) if per_frame else None,
                           "notes": f"folder {info['bytes'] / sources:.3f} of static.ply + dynamic.npz, "
                                    f"{fps:.1f} fps software GL", "device": "cpu"}]}
    out = ROOT / "bench" / "results" / "web_viewer.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps({k: v for k, v in res.items() if k not in ("psnr_vs_render", "table_rows")}, indent=1))


if __name__ == "__main__":
    main()
