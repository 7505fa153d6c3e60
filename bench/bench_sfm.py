"""Stage 04 benchmark: pose accuracy and seconds per frame of SfM with dynamic masks.

Cases (each skipped, with the reason in the JSON, when its data or generator is absent):
- courtyard:  dshgs.synth courtyard (20 frames 256x144, guessed K), ground-truth dynamic
              masks as the 03 input; incremental and global mapping on the same matches;
              rotation error / ATE after Sim3 against the truth, and 3D points whose
              projection lands on a moving object (with masks, and without for contrast).
- courtyard40: the same scene with 40 frames (the demo size): exhaustive matching.
- tripod:     dshgs.synth tripod (fixed camera): the outcome must be mode "fixed".
- rotate:     tests/sfm_testscene.py rotating camera, guessed K: mode "rotation",
              rotation error and the self-calibrated focal length.
- fox:        $DSHGS_DATA/fox ingested at max_side 480 (50 photos), against transforms.json
              (OpenGL camera-to-world -> OpenCV): registered frames, median rotation error;
              incremental and global.
- tennis:     $DSHGS_DATA/tennis (a pan, 24 frames 448x256) with its object masks as the 03
              input: the outcome (rotation fallback), and how far the recovered rotations'
              homography K R_i R_0^T K^-1 maps a pixel grid from where the dataset's
              background homographies (homographies.txt, made at 854x480) put it.
- motion:     the motion verdict (general / fixed / rotation) on real clips: DAVIS
              breakdance (nearly fixed camera), car-roundabout, tennis (a pan), bedroom.
Writes bench/results/sfm.json and prints a markdown table. Seconds on a shared 2-core
machine are noisy (other jobs run beside it); they never decide a test.
"""
from __future__ import annotations

import argparse
import logging
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("DSHGS_DATA", ROOT.parent / "shared" / "data"))
sys.path.insert(0, str(ROOT / "tests"))

import pycolmap  # noqa: E402

from dshgs import io  # noqa: E402
from dshgs.eval.pose import pose_errors  # noqa: E402
from dshgs.params import configure  # noqa: E402
from dshgs.sfm import colmap, reconstruct  # noqa: E402
from dshgs.sfm.config import SfmConfig  # noqa: E402
from dshgs.sfm.camera import camera_spec  # noqa: E402
from dshgs.sfm.degenerate import analyse_motion  # noqa: E402
from dshgs.sfm.colmap_model import poses_by_name  # noqa: E402

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
log = logging.getLogger("bench_sfm")


def _errors(est: list, gt: list) -> dict:
    e = pose_errors(est, gt)
    return {k: e[k] for k in ("registered", "frames", "rot_err_deg", "rot_err_deg_median", "rot_err_deg_max",
                              "ate", "ate_rel", "rot_align")}


def _points_on_movers(rec: pycolmap.Reconstruction, masks_dir: Path) -> int:
    """3D points with at least one observing image where the point projects into the
    ground-truth dynamic mask."""
    masks, bad = {}, 0
    for p in rec.points3D.values():
        for el in p.track.elements:
            im = rec.images[el.image_id]
            if im.name not in masks:
                masks[im.name] = io.read_mask(masks_dir / im.name)
            uv, m = im.project_point(p.xyz), masks[im.name]
            if uv is None:
                continue
            c, r = int(np.floor(uv[0])), int(np.floor(uv[1]))
            if 0 <= r < m.shape[0] and 0 <= c < m.shape[1] and m[r, c]:
                bad += 1
                break
    return bad


def _synth_source(scene: Path, src: Path, K_source: str = "guess") -> Path:
    from sfm_testscene import make_source

    return make_source(scene, src, K_source=K_source)


def _run(frames_dir: Path, camera: dict, work: Path, dynamic: Path | None, params: dict, gt: list | None,
         masks_for_check: Path | None = None, also_global: bool = True) -> dict:
    frames = sorted(frames_dir.glob("*.png"))
    n = len(frames)
    t0 = time.perf_counter()
    res = reconstruct(frames, camera, configure(SfmConfig, **params), work, dynamic, log)
    total = time.perf_counter() - t0
    reg = res.registration
    tm = reg["timings_s"]
    out = {"frames": n, "mode": res.mode, "matcher": reg["matcher"], "registered": reg["registered"],
           "points": reg["num_points"], "reproj_px": reg["reprojection_error_px"]["mean"],
           "focal_px": reg["camera"]["K"][0][0],
           "s_per_frame": {"extract": tm["extract"] / n, "match": tm["match"] / n,
                           "map_" + (res.mode if res.mode != "incremental" else "incremental"): tm.get("map", 0.0) / n},
           "total_s": total, "warnings": reg["warnings"], "features": reg.get("features"),
           "mapping_attempts": len(reg.get("mapping_attempts") or [None])}
    if gt is not None:
        out["pose"] = _errors(res.world_to_camera, gt)
    if masks_for_check is not None:
        out["points_on_movers"] = _points_on_movers(res.reconstruction, masks_for_check)
    if also_global and res.mode == "incremental":
        spec = camera_spec(camera, params.get("camera_model", "auto"), params.get("refine_intrinsics", False))
        t0 = time.perf_counter()
        models = colmap.map_global(work / "database.db", frames_dir, work / "global", spec, 2, 0, min(10, n // 2))
        dt = time.perf_counter() - t0
        g = {"s_per_frame_map": dt / n, "models": [m.num_reg_images() for m in models]}
        if models:
            poses = poses_by_name(models[0])
            est = [poses.get(f.name) for f in frames]
            g.update(registered=sum(T is not None for T in est), points=models[0].num_points3D(),
                     reproj_px=models[0].compute_mean_reprojection_error())
            if gt is not None:
                g["pose"] = _errors(est, gt)
            if masks_for_check is not None:
                g["points_on_movers"] = _points_on_movers(models[0], masks_for_check)
        out["global"] = g
        out["s_per_frame"]["map_global"] = dt / n
    return out


def case_courtyard(tmp: Path, frames: int) -> dict:
    import dshgs.synth as synth

    scene = synth.generate("courtyard", tmp / f"court{frames}", frames=frames, size=(256, 144), seed=0,
                           progress=False)
    src = _synth_source(scene, tmp / f"court{frames}_src")
    gt = [f["world_to_camera"] for f in io.read_json(scene / "cameras.json")["frames"]]
    cam = io.read_json(src / "camera.json")
    res = {"masked": _run(src / "frames", cam, tmp / f"w_court{frames}", scene / "masks", {}, gt,
                          masks_for_check=scene / "masks")}
    if frames <= 20:
        res["unmasked"] = _run(src / "frames", cam, tmp / f"w_court{frames}_nomask", None, {}, gt,
                               masks_for_check=scene / "masks", also_global=False)
    return res


def case_tripod(tmp: Path) -> dict:
    import dshgs.synth as synth

    scene = synth.generate("tripod", tmp / "tripod", frames=16, size=(256, 144), seed=0, progress=False)
    src = _synth_source(scene, tmp / "tripod_src")
    return _run(src / "frames", io.read_json(src / "camera.json"), tmp / "w_tripod", scene / "masks", {}, None)


def case_rotate(tmp: Path) -> dict:
    from sfm_testscene import make_scene

    src, scene = make_scene(tmp / "rotate", motion="rotate", frames=16, K_source="guess")
    gt_cams = io.read_json(scene / "cameras.json")
    gt = [f["world_to_camera"] for f in gt_cams["frames"]]
    out = _run(src / "frames", io.read_json(src / "camera.json"), tmp / "w_rotate", scene / "masks", {}, gt)
    out["focal_true_px"] = gt_cams["K"][0][0]
    return out


def case_fox(tmp: Path) -> dict:
    from dshgs.sources import ingest, open_source

    fox = DATA / "fox"
    if not (fox / "transforms.json").exists():
        return {"skipped": f"{fox} absent (set DSHGS_DATA)"}
    src = tmp / "fox_src"
    ingest(open_source(fox / "images", {"max_side": 480}), src, progress=False)
    cam = io.read_json(src / "camera.json")
    tj = io.read_json(fox / "transforms.json")
    c2w = {Path(f["file_path"]).stem: np.asarray(f["transform_matrix"]) for f in tj["frames"]}
    gt = [np.linalg.inv(c2w[name] @ GL_TO_CV) for name in cam["frame_names"]]
    return _run(src / "frames", cam, tmp / "w_fox", None, {}, gt)


def case_tennis(tmp: Path, frames: int = 24, params: dict | None = None) -> dict:
    from dshgs.sources import ingest, open_source

    root = DATA / "tennis"
    if not (root / "homographies.txt").exists():
        return {"skipped": f"{root} absent (set DSHGS_DATA)"}
    tag = f"tennis_{frames}" + "".join(f"_{k}-{v}" for k, v in sorted((params or {}).items()))
    src = tmp / f"{tag}_src"
    ingest(open_source(root / "rgb", {"end": frames}), src, progress=False)
    cam = io.read_json(src / "camera.json")
    masks = tmp / f"{tag}_03"
    masks.mkdir()
    for k, p in enumerate(sorted((root / "mask" / "01").glob("*.png"))[:frames]):
        io.write_mask(masks / f"{k:05d}.png", io.read_mask(p))
    frames_dir = src / "frames"
    t0 = time.perf_counter()
    res = reconstruct(sorted(frames_dir.glob("*.png")), cam, configure(SfmConfig, **(params or {})), tmp / f"w_{tag}",
                      masks, log)
    n = len(res.world_to_camera)
    lines = (root / "homographies.txt").read_text().splitlines()
    ref_w, ref_h = (float(v) for v in lines[0].split()[1:3])
    H_ref = [np.array([float(v) for v in ln.split()]).reshape(3, 3) for ln in lines[2:] if ln.strip()]
    W, H = cam["width"], cam["height"]
    S = np.diag([W / ref_w, H / ref_h, 1.0])
    u, v = np.meshgrid(np.linspace(20, W - 20, 12), np.linspace(20, H - 20, 8))
    X = np.c_[u.ravel(), v.ravel(), np.ones(u.size)]

    def apply(Hm):
        p = X @ Hm.T
        return p[:, :2] / p[:, 2:3]

    K = np.asarray(res.registration["camera"]["K"])
    per_frame = {}
    if res.mode == "rotation":
        R0 = res.world_to_camera[0][:3, :3]
        for i in sorted({5, 10, 15, 23, 35, 50, n - 1} & set(range(n))):
            Hg = S @ H_ref[i] @ np.linalg.inv(S)          # frame 0 -> frame i, our pixels
            Ho = K @ res.world_to_camera[i][:3, :3] @ R0.T @ np.linalg.inv(K)
            per_frame[i] = {"median_px": float(np.median(np.linalg.norm(apply(Ho) - apply(Hg), axis=1))),
                            "motion_px": float(np.median(np.linalg.norm(apply(Hg) - X[:, :2], axis=1)))}
    reg = res.registration
    return {"frames": n, "params": params or {}, "mode": res.mode, "registered": reg["registered"],
            "focal_px": float(K[0, 0]), "warnings": reg["warnings"], "homography_transfer": per_frame,
            "rotation_refine": reg.get("rotation_refine"),
            "s_per_frame": {"extract": reg["timings_s"]["extract"] / n, "match": reg["timings_s"]["match"] / n,
                            "map": reg["timings_s"]["map"] / n}, "total_s": time.perf_counter() - t0}


def case_motion(tmp: Path, frames: int = 24) -> dict:
    """Motion verdicts on real clips (features + sequential matching only, no mapping)."""
    from dshgs.sources import ingest, open_source

    clips = {"breakdance": DATA / "davis" / "breakdance" / "frames",
             "car-roundabout": DATA / "davis" / "car-roundabout" / "frames",
             "tennis": DATA / "tennis" / "rgb", "bedroom": DATA / "bedroom" / "frames"}
    out = {}
    for name, path in clips.items():
        if not path.exists():
            out[name] = {"skipped": f"{path} absent (set DSHGS_DATA)"}
            continue
        src = tmp / f"motion_{name}"
        ingest(open_source(path, {"max_side": 480, "end": frames}), src, progress=False)
        cam = io.read_json(src / "camera.json")
        names = sorted(p.name for p in (src / "frames").glob("*.png"))
        spec = camera_spec(cam)
        db = tmp / f"motion_{name}.db"
        t0 = time.perf_counter()
        colmap.extract(db, src / "frames", names, spec, None, 4096, 2)
        colmap.match(db, "sequential", 10, 2, 0)
        rep = analyse_motion(db, names, (cam["width"], cam["height"]))
        out[name] = {"frames": len(names), "verdict": rep.verdict, "why": rep.why,
                     "static_share": rep.static_share, "rotation_share": rep.rotation_share,
                     "s_per_frame": (time.perf_counter() - t0) / len(names)}
    return out


def _row(name: str, r: dict) -> str:
    if "skipped" in r:
        return f"| {name} | skipped: {r['skipped']} |||||||"
    p = r.get("pose") or {}
    sp = r["s_per_frame"]
    fmt = lambda v, d=3: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
    maps = ", ".join(f"{k[4:]} {v:.2f}" for k, v in sp.items() if k.startswith("map"))
    return (f"| {name} | {r['mode']} | {r['registered']}/{r['frames']} | {fmt(p.get('rot_err_deg'))} / "
            f"{fmt(p.get('rot_err_deg_median'))} | {fmt(p.get('ate_rel'), 4)} | {r['points']} | "
            f"{r.get('points_on_movers', '-')} | {sp['extract']:.2f} / {sp['match']:.2f} / {maps} |")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "sfm.json")
    ap.add_argument("--only", nargs="*", help="cases to run (default: all)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    cases = {"courtyard": lambda t: case_courtyard(t, 20), "courtyard40": lambda t: case_courtyard(t, 40),
             "tripod": case_tripod, "rotate": case_rotate, "fox": case_fox, "tennis": case_tennis,
             "tennis_chained": lambda t: case_tennis(t, 24, {"rotation_refine": False}),
             "tennis70": lambda t: case_tennis(t, 70),
             "tennis70_chained": lambda t: case_tennis(t, 70, {"rotation_refine": False}),
             "motion": case_motion}
    results = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                           "pycolmap": pycolmap.__version__,
                           "note": "shared 2-core machine; seconds are noisy"}, "cases": {}}
    with tempfile.TemporaryDirectory(prefix="bench_sfm_") as tmp:
        for name, fn in cases.items():
            if args.only and name not in args.only:
                continue
            t0 = time.perf_counter()
            try:
                results["cases"][name] = fn(Path(tmp))
            except ImportError as e:
                results["cases"][name] = {"skipped": f"{e}"}
            print(f"{name}: {time.perf_counter() - t0:.0f}s", file=sys.stderr)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.only and args.out.is_file():   # a partial run keeps the other cases' results
        kept = io.read_json(args.out)
        kept.setdefault("cases", {}).update(results["cases"])
        results = {**kept, "machine": results["machine"]}
    io.write_json(args.out, results)
    print("| case | mode | registered | rot err mean / median (deg) | ATE / length | points | points on movers |"
          " s/frame extract / match / map |")
    print("|---|---|---|---|---|---|---|---|")
    for name, r in results["cases"].items():
        if name == "motion" or name.startswith("tennis"):
            continue
        subs = {name: r} if "mode" in r or "skipped" in r else {f"{name} {k}": v for k, v in r.items()}
        for sub, rr in subs.items():
            print(_row(sub, rr))
            if "global" in rr and "registered" in rr["global"]:
                g = rr["global"]
                gp = g.get("pose") or {}
                print(f"| {sub} (global) | global | {g['registered']}/{rr['frames']} | "
                      f"{gp.get('rot_err_deg', float('nan')):.3f} / {gp.get('rot_err_deg_median', float('nan')):.3f} | "
                      f"{gp.get('ate_rel', float('nan')):.4f} | {g['points']} | {g.get('points_on_movers', '-')} | "
                      f"map {g['s_per_frame_map']:.2f} |")
    for case in ("tennis", "tennis_chained", "tennis70", "tennis70_chained"):
        t = results["cases"].get(case)
        if not t or "skipped" in t:
            continue
        hts = ", ".join(f"frame {i}: {e['median_px']:.1f} px of {e['motion_px']:.0f} px motion"
                        for i, e in t["homography_transfer"].items())
        print(f"\n{case}: mode {t['mode']}, {t['registered']}/{t['frames']} frames, focal {t['focal_px']:.0f} px; "
              f"grid transfer vs homographies.txt: {hts or 'n/a'}")
    if "motion" in results["cases"]:
        print("\n| clip | verdict | static share | rotation-like share |\n|---|---|---|---|")
        for clip, r in results["cases"]["motion"].items():
            if "skipped" in r:
                print(f"| {clip} | skipped | | |")
            else:
                print(f"| {clip} | {r['verdict']} | {r['static_share']:.2f} | {r['rotation_share']:.2f} |")
    return results


if __name__ == "__main__":
    main()
