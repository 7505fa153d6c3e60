"""Stage 05 benchmark: held-out PSNR/SSIM, Gaussians and wall time of the static model.

    .venv/bin/python bench/bench_static.py [--only still|fox] [--threads 1]

- still: `dshgs synth still` at the demo's size (256x144, 40 frames), 04_sfm made from
  ground truth (GT cameras, 20000 points back-projected from the GT depth), the stage's
  cpu-profile defaults. Must reach >= 30 dB held-out PSNR.
- fox: ../shared/data/fox (instant-ngp, 50 images 1080x1920) at max side 240, frames
  undistorted with the given k1 k2 p1 p2, GT poses (OpenGL camera-to-world -> OpenCV
  world_to_camera: flip the camera's y and z axes), points triangulated from SIFT
  matches between nearby frames with those poses (no stage 04 involved), cpu defaults.

Writes bench/results/static.json and bench/results/static_fox_psnr_time.png (held-out
PSNR against training wall time). Timings are of this (shared, 2-core) machine: noisy.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
DATA = Path(os.environ.get("DSHGS_DATA", ROOT.parent / "shared" / "data"))


def _stage():
    import importlib.util

    spec = importlib.util.spec_from_file_location("stage05", ROOT / "stages/05_static/stage.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run_stage(src: Path, cls: Path | None, sfm: Path, out: Path, **overrides) -> tuple[dict, dict, dict]:
    from dshgs.stage import Context

    stage = _stage()
    params = dict(stage.PARAMS, **overrides)
    inputs = {"source": src, "03_classify": cls if cls is not None else out.parent / "no-03", "04_sfm": sfm}
    ctx = Context(out=out, inputs=inputs, params=params, show_progress=sys.stderr.isatty())
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    counts = stage.run(ctx)
    wall = time.perf_counter() - t0
    metrics = json.loads((out / "metrics.json").read_text())
    curves = json.loads((out / "curves.json").read_text())
    metrics["bench_wall_seconds"] = round(wall, 1)
    return counts, metrics, curves


def summary(metrics: dict, counts: dict) -> dict:
    return {"heldout_psnr": metrics["holdout"]["psnr"], "heldout_ssim": metrics["holdout"]["ssim"],
            "heldout_frames": metrics["holdout"]["frames"],
            "train_psnr": metrics["train"]["psnr"], "train_ssim": metrics["train"]["ssim"],
            "gaussians": counts["static_gaussians"], "steps": metrics["steps"],
            "train_wall_seconds": metrics["train_wall_seconds"],
            "stage_wall_seconds": metrics["wall_seconds"], "frame_size": metrics["frame_size"],
            "train_size": metrics["train_size"], "sfm_points": metrics["sfm_points"],
            "registered": metrics["registered"]}


# -- still ------------------------------------------------------------------------------
def bench_still(work: Path) -> dict:
    from dshgs.synth import generate
    from dshgs.synth.oracle import sfm_from_scene, source_from_scene

    scene = generate("still", work / "still", frames=40, size=(256, 144), seed=0)
    src = source_from_scene(scene, work / "still_source")
    sfm = sfm_from_scene(scene, work / "still_04", n_points=20000, seed=0)
    counts, metrics, curves = run_stage(src, None, sfm, work / "still_05")
    res = summary(metrics, counts)
    res.update(scene="synth still 256x144, 40 frames, GT cameras, 20000 GT-depth points",
               curve={"step": curves["eval_step"], "wall": curves["eval_wall"],
                      "heldout_psnr": [round(p, 3) for p in curves["eval_psnr"]],
                      "gaussians": curves["eval_gaussians"]},
               passes_30db=bool(res["heldout_psnr"] is not None and res["heldout_psnr"] >= 30.0))
    return res


# -- fox --------------------------------------------------------------------------------
def fox_inputs(fox: Path, work: Path, max_side: int = 240) -> tuple[Path, Path]:
    """source/ (undistorted frames, camera.json) and 04_sfm/ from the instant-ngp json."""
    from dshgs import io
    from dshgs.geometry.normalization import scene_normalization
    from dshgs.synth.oracle import write_points_model

    meta = json.loads((fox / "transforms.json").read_text())
    frames = [f for f in meta["frames"] if (fox / f["file_path"]).is_file()]
    frames.sort(key=lambda f: f["file_path"])
    w0, h0 = int(meta["w"]), int(meta["h"])
    s = max_side / max(w0, h0)
    W, H = int(round(w0 * s)), int(round(h0 * s))
    K = np.array([[meta["fl_x"] * W / w0, 0, meta["cx"] * W / w0],
                  [0, meta["fl_y"] * H / h0, meta["cy"] * H / h0], [0, 0, 1.0]])
    dist = np.array([meta.get("k1", 0), meta.get("k2", 0), meta.get("p1", 0), meta.get("p2", 0)])
    src, sfm = work / "fox_source", work / "fox_04"
    images, poses = [], []
    flip = np.diag([1.0, -1.0, -1.0, 1.0])   # OpenGL camera axes -> OpenCV
    for i, f in enumerate(frames):
        img = cv2.resize(io.read_image(fox / f["file_path"]), (W, H), interpolation=cv2.INTER_AREA)
        # K is in COLMAP's pixel convention; OpenCV's undistort wants pixel centres at integers
        Kc = K.copy()
        Kc[:2, 2] -= 0.5
        img = cv2.undistort(img, Kc, dist, None, Kc)
        io.write_image(src / "frames" / f"{i:05d}.png", img)
        images.append(img)
        poses.append(np.linalg.inv(np.asarray(f["transform_matrix"], np.float64) @ flip))
    io.write_json(src / "camera.json", {"width": W, "height": H, "fps": 10.0, "K": K.tolist(),
                                        "K_source": "source", "world_to_camera": None})
    xyz, rgb = triangulate(images, poses, K)
    centers = np.array([np.linalg.inv(T)[:3, 3] for T in poses])
    io.write_json(sfm / "cameras.json", {"width": W, "height": H, "fps": 10.0, "K": K.tolist(),
                                         "frames": [{"file": f"frames/{i:05d}.png",
                                                     "world_to_camera": T.tolist()}
                                                    for i, T in enumerate(poses)]})
    io.write_json(sfm / "normalization.json", scene_normalization(centers, xyz))
    write_points_model(sfm / "sparse", xyz, rgb, W, H, K)
    return src, sfm


def triangulate(images: list[np.ndarray], poses: list[np.ndarray], K: np.ndarray,
                gaps=(1, 2, 3), max_err_px: float = 1.0, min_angle_deg: float = 2.0
                ) -> tuple[np.ndarray, np.ndarray]:
    """Points from SIFT matches (ratio 0.75) between frames i and i+gap with known poses:
    kept when in front of both cameras, reprojecting within max_err_px in both and seen
    under at least min_angle_deg of parallax. xyz [M,3] world, rgb uint8 [M,3]."""
    sift = cv2.SIFT_create(nfeatures=3000)
    feats = [sift.detectAndCompute(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), None) for im in images]
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    Kc = K.copy()
    Kc[:2, 2] -= 0.5   # OpenCV keypoints have pixel centres at integers
    xyz, rgb = [], []
    for i in range(len(images)):
        for g in gaps:
            j = i + g
            if j >= len(images) or feats[i][1] is None or feats[j][1] is None:
                continue
            pairs = matcher.knnMatch(feats[i][1], feats[j][1], k=2)
            good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < 0.75 * n.distance]
            if len(good) < 8:
                continue
            a = np.float64([feats[i][0][m.queryIdx].pt for m in good])
            b = np.float64([feats[j][0][m.trainIdx].pt for m in good])
            Pa, Pb = Kc @ poses[i][:3], Kc @ poses[j][:3]
            X = cv2.triangulatePoints(Pa, Pb, a.T, b.T)
            X = (X[:3] / X[3]).T
            ok = np.ones(len(X), bool)
            for P, T, uv in ((Pa, poses[i], a), (Pb, poses[j], b)):
                cam = X @ T[:3, :3].T + T[:3, 3]
                proj = (X @ P[:, :3].T + P[:, 3])
                ok &= cam[:, 2] > 0
                ok &= np.linalg.norm(proj[:, :2] / proj[:, 2:3] - uv, axis=1) < max_err_px
            ca, cb = np.linalg.inv(poses[i])[:3, 3], np.linalg.inv(poses[j])[:3, 3]
            ra, rb = X - ca, X - cb
            cos = (ra * rb).sum(1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1) + 1e-12)
            ok &= cos < np.cos(np.radians(min_angle_deg))
            px = np.round(a[ok]).astype(int)
            px[:, 0] = px[:, 0].clip(0, images[i].shape[1] - 1)
            px[:, 1] = px[:, 1].clip(0, images[i].shape[0] - 1)
            xyz.append(X[ok])
            rgb.append(images[i][px[:, 1], px[:, 0]])
    return np.concatenate(xyz), np.concatenate(rgb).astype(np.uint8)


def bench_fox(work: Path) -> dict | None:
    fox = DATA / "fox"
    if not (fox / "transforms.json").is_file():
        print(f"{fox} absent: set DSHGS_DATA to the shared data folder; fox skipped")
        return None
    t0 = time.perf_counter()
    src, sfm = fox_inputs(fox, work)
    prep = time.perf_counter() - t0
    counts, metrics, curves = run_stage(src, None, sfm, work / "fox_05")
    res = summary(metrics, counts)
    res.update(scene="fox (instant-ngp), 50 frames at max side 240, undistorted, GT poses, "
                     "SIFT points triangulated with the GT poses",
               prep_seconds=round(prep, 1),
               curve={"step": curves["eval_step"], "wall": curves["eval_wall"],
                      "heldout_psnr": [round(p, 3) for p in curves["eval_psnr"]],
                      "gaussians": curves["eval_gaussians"]})
    plot_psnr_time(RESULTS / "static_fox_psnr_time.png", curves, res)
    return res


def plot_psnr_time(path: Path, curves: dict, res: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=100)
    ax.plot(curves["eval_wall"], curves["eval_psnr"], "o-")
    for s, w, p in zip(curves["eval_step"][::3], curves["eval_wall"][::3], curves["eval_psnr"][::3]):
        ax.annotate(f"{s}", (w, p), textcoords="offset points", xytext=(4, -10), fontsize=7)
    ax.set(xlabel="training wall time (s), 2-core CPU", ylabel="held-out PSNR (dB)",
           title=f"05_static on fox {res['train_size'][0]}x{res['train_size'][1]}: "
                 f"{res['gaussians']} Gaussians, {res['heldout_psnr']} dB")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=["still", "fox"])
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (1: deterministic, and faster than 2 on a busy machine)")
    ap.add_argument("--work", type=Path, help="keep the scenes and artifacts here")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    out_file = RESULTS / "static.json"
    results = json.loads(out_file.read_text()) if out_file.is_file() else {}
    with tempfile.TemporaryDirectory(prefix="bench_static_") as tmp:
        work = args.work or Path(tmp)
        for name, fn in (("still", bench_still), ("fox", bench_fox)):
            if args.only and args.only != name:
                continue
            r = fn(work)
            if r is not None:
                results[name] = r
                print(name, json.dumps({k: v for k, v in r.items() if k != "curve"}))
    results["machine"] = {"cpu_threads": args.threads, "platform": platform.platform(),
                          "torch": torch.__version__, "note": "shared 2-core machine: timings are noisy"}
    results["params"] = dict(_stage().PARAMS)
    RESULTS.mkdir(parents=True, exist_ok=True)
    out_file.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {out_file}")


if __name__ == "__main__":
    main()
