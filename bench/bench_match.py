"""Stage 02 benchmark: accuracy and speed of every available matcher backend.

Sections (each skipped, with the reason in the JSON, when its data is absent):
- kitti:  $DSHGS_DATA/kitti06 pairs 12-13, 13-14, 12-14, 14-17: relative pose from the
          matches (essential matrix, MAGSAC, 1 px) against ground truth, and the share of
          matches within 1 / 3 px (Sampson) of the TRUE epipolar geometry.
- synth:  a dshgs.synth "courtyard" (40 frames 256x144), pairs (t, t+delta): static matches
          reprojected through the true depth and poses (median error, outliers > 3 px), and
          what the classifier will see: the share of matches on the moving objects that are
          off the true epipolar geometry by more than 1 px.
- pairs:  $DSHGS_DATA/pairs (wide baseline): matches and fundamental-matrix inliers (2 px).
- davis:  $DSHGS_DATA/davis, a classifier proxy that picks the default mode and delta:
          per pair, E from the matches (K guessed as the pipeline does, f = 1.2 max side),
          then the ratio consistent/all matches inside the ground-truth moving-object mask
          and outside it; a good matcher for the classifier keeps the outside ratio high
          and the inside ratio low (ordered = share of pairs where inside < outside).
- speed:  pairs per second and matches per pair per backend, on KITTI and DAVIS sizes.
Writes bench/results/match.json and prints a markdown table. Timings on a shared 2-core
machine are noisy; they never decide a test.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("DSHGS_DATA", ROOT.parent / "shared" / "data"))

from dshgs import io  # noqa: E402
from dshgs.geometry import epipolar as ep  # noqa: E402
from dshgs.match import make_matcher  # noqa: E402
from dshgs.match.accuracy import (kitti_K, kitti_world_to_camera, points_in_mask,  # noqa: E402
                                  pose_errors, reproject)
from dshgs.match.roma import romatch_available  # noqa: E402


def backends() -> dict[str, dict]:
    out = {"dense": {}, "sift": {}}
    rw, dw = os.environ.get("DSHGS_ROMA_WEIGHTS", ""), os.environ.get("DSHGS_DINOV2_WEIGHTS", "")
    if romatch_available() and rw and dw:
        import torch
        out["roma"] = {"roma_weights": rw, "dinov2_weights": dw,
                       "device": "cuda" if torch.cuda.is_available() else "cpu"}
    return out


def timed(matcher, a, b, seed=0):
    t0 = time.perf_counter()
    res = matcher.match(a, b, seed=seed)
    return res, time.perf_counter() - t0


KITTI_PAIRS = [(12, 13), (13, 14), (12, 14), (14, 17)]


def kitti_frames(d: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    """The shared KITTI frames' poses, K and images (by frame number)."""
    return (np.loadtxt(d / "06.txt"), kitti_K(),
            {k: io.read_image(d / f"kitti06-{k}-color.png") for k in (12, 13, 14, 17)})


def kitti_pair(m, imgs: dict, poses: np.ndarray, K: np.ndarray, a: int, b: int):
    """Match KITTI frames a, b: (result, seconds, pose_errors at 1 px, Sampson distance of each
    match to the true epipolar geometry)."""
    res, s = timed(m, imgs[a], imgs[b])
    Ta, Tb = kitti_world_to_camera(poses[a]), kitti_world_to_camera(poses[b])
    R, t = ep.relative_motion(Ta, Tb)
    dist = ep.sampson_distance(ep.fundamental_from_essential(ep.essential_from_pose(R, t), K),
                               res.ptsA, res.ptsB)
    return res, s, pose_errors(res.ptsA, res.ptsB, K, Ta, Tb, threshold_px=1.0), dist


def bench_kitti(names):
    d = DATA / "kitti06"
    if not d.is_dir():
        return {"skipped": f"{d} absent"}
    poses, K, imgs = kitti_frames(d)
    out = {"K_note": "KITTI cx, cy are pixel-index convention; +0.5 for COLMAP", "backends": {}}
    for name, conf in names.items():
        m = make_matcher(name, **conf)
        rows, secs = {}, []
        for a, b in KITTI_PAIRS:
            res, s, e, dist = kitti_pair(m, imgs, poses, K, a, b)
            secs.append(s)
            rows[f"{a}-{b}"] = {"matches": len(res), **{k: _r(v) for k, v in e.items()},
                                "true_epipolar_lt1px": _r(np.mean(dist < 1)),
                                "true_epipolar_lt3px": _r(np.mean(dist < 3)), "seconds": _r(s)}
        out["backends"][name] = {"pairs": rows, "image": "1226x370",
                                 "pairs_per_second": _r(len(secs) / sum(secs))}
    return out


def bench_synth(names, delta=5, frames=40):
    try:
        from dshgs.synth import generate
    except ImportError as e:
        return {"skipped": f"dshgs.synth unavailable ({e})"}
    with tempfile.TemporaryDirectory() as tmp:
        scene = generate("courtyard", Path(tmp) / "court", frames=frames, size=(256, 144), seed=0,
                         progress=False)
        cams = json.loads((scene / "cameras.json").read_text())
        K = np.asarray(cams["K"])
        T = [np.asarray(f["world_to_camera"]) for f in cams["frames"]]
        out = {"scene": f"courtyard {frames} frames 256x144", "delta": delta, "backends": {}}
        variants = dict(names)
        if "dense" in names:  # stage 02's default for delta > 1: consecutive flows composed
            variants["dense-chained"] = {**names["dense"], "chain": True}
            variants["dense"] = {**names["dense"], "chain": False}
        frame_cache: dict[int, np.ndarray] = {}

        def frame(t: int) -> np.ndarray:
            if t not in frame_cache:
                frame_cache[t] = io.read_image(scene / "frames" / f"{t:05d}.png")
            return frame_cache[t]

        for name, conf in variants.items():
            m = make_matcher(name.split("-")[0], **conf)
            errs, dyn_off, dyn_n, n, secs = [], [], 0, [], []
            for i in range(0, frames - delta, 3):
                j = i + delta
                A, B = frame(i), frame(j)
                if name == "dense-chained":
                    t0 = time.perf_counter()
                    res = m.match_in_sequence(i, j, frame, seed=i)
                    s = time.perf_counter() - t0
                else:
                    res, s = timed(m, A, B, seed=i)
                secs.append(s)
                n.append(len(res))
                true_b, valid = reproject(res.ptsA, np.load(scene / "depth" / f"{i:05d}.npy"), K,
                                          T[i], T[j])
                dyn_a = points_in_mask(res.ptsA, io.read_mask(scene / "masks" / f"{i:05d}.png"))
                dyn_b = points_in_mask(res.ptsB, io.read_mask(scene / "masks" / f"{j:05d}.png"))
                keep = valid & ~dyn_a & ~dyn_b
                errs.append(np.linalg.norm(true_b[keep] - res.ptsB[keep], axis=1))
                R, t = ep.relative_motion(T[i], T[j])
                F = ep.fundamental_from_essential(ep.essential_from_pose(R, t), K)
                dist = ep.sampson_distance(F, res.ptsA, res.ptsB)
                dyn_off.append(dist[dyn_a] > 1.0)
                dyn_n += int(dyn_a.sum())
            e = np.concatenate(errs) if errs else np.zeros(0)
            off = np.concatenate(dyn_off) if dyn_off else np.zeros(0, bool)
            out["backends"][name] = {
                "pairs": len(n), "matches_per_pair": _r(np.mean(n)),
                "static_matches": int(len(e)), "median_reproj_px": _r(np.median(e)),
                "outliers_gt3px": _r(np.mean(e > 3)), "share_gt1px": _r(np.mean(e > 1)),
                "dynamic_matches_per_pair": _r(dyn_n / max(len(n), 1)),
                "dynamic_off_true_epipolar_gt1px": _r(off.mean()) if len(off) else None,
                "pairs_per_second": _r(len(secs) / sum(secs))}
    return out


def bench_pairs(names):
    d = DATA / "pairs"
    if not d.is_dir():
        return {"skipped": f"{d} absent"}
    out = {"note": ("inliers of each backend's own F (MAGSAC, 2 px). A smooth but wrong flow "
                    "field also fits some F, so for sacre_coeur the matches are also scored "
                    "against SIFT's F (76 of 120 SIFT matches agree with it: a usable "
                    "reference); toronto (~10x zoom) has none")}
    for scene in ("sacre_coeur", "toronto"):
        A, B = io.read_image(d / f"{scene}_A.jpg"), io.read_image(d / f"{scene}_B.jpg")
        out[scene] = {"sizes": [list(A.shape[:2]), list(B.shape[:2])]}
        results = {}
        for name, conf in names.items():
            res, s = timed(make_matcher(name, **conf), A, B)
            F, inl = ep.estimate_fundamental(res.ptsA, res.ptsB, threshold_px=2.0)
            results[name] = (res, F)
            out[scene][name] = {"matches": len(res), "inliers_F_2px": int(inl.sum()),
                                "inlier_ratio": _r(inl.mean()) if len(inl) else 0.0,
                                "seconds": _r(s)}
        F_ref = results.get("sift", (None, None))[1] if scene == "sacre_coeur" else None
        if F_ref is not None:
            for name, (res, _) in results.items():
                agree = ep.sampson_distance(F_ref, res.ptsA, res.ptsB) < 2.0
                out[scene][name]["agree_with_sift_F_2px"] = _r(agree.mean())
    return out


def bench_davis(configs, every=10, max_side=480):
    """configs: {label: (backend, conf, delta)}."""
    root = DATA / "davis"
    if not root.is_dir():
        return {"skipped": f"{root} absent"}
    import cv2

    out = {"note": ("ratio = consistent / all matches (E, MAGSAC, 1 px, f = 1.2 max side); "
                    "inside/outside the ground-truth moving-object mask; ordered = share of "
                    "pairs with inside < outside; frames shrunk to max side "
                    f"{max_side} as the cpu profile does"), "configs": {}}
    clips = sorted(p.name for p in root.iterdir() if (p / "frames").is_dir())
    cache = {}

    def frame(seq, t):
        key = (seq, t)
        if key not in cache:
            fr = sorted((root / seq / "frames").glob("*.jpg"))
            ms = sorted((root / seq / "masks").glob("*.png"))
            img = io.read_image(fr[t])
            s = max_side / max(img.shape[:2])
            size = (int(round(img.shape[1] * s)), int(round(img.shape[0] * s)))
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
            mask = cv2.resize(io.read_mask(ms[t]).astype(np.uint8), size,
                              interpolation=cv2.INTER_NEAREST) > 0
            cache[key] = (img, mask)
        return cache[key]

    for label, (name, conf, delta) in configs.items():
        m = make_matcher(name, **conf)
        per_clip, secs, nmatch = {}, [], []
        for seq in clips:
            T = len(list((root / seq / "frames").glob("*.jpg")))
            rin, rout, din, dout, blind = [], [], [], [], 0
            for i in range(0, T - delta, every):
                (A, mA), (B, _) = frame(seq, i), frame(seq, i + delta)
                res, s = timed(m, A, B, seed=i)
                secs.append(s)
                nmatch.append(len(res))
                h, w = mA.shape
                f = 1.2 * max(h, w)
                K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
                _, inl = ep.estimate_essential(res.ptsA, res.ptsB, K, 1.0)
                inside = points_in_mask(res.ptsA, mA)
                if inside.sum() < 5 or (~inside).sum() < 5:
                    blind += 1  # nothing to judge the object by in this pair
                    continue
                rin.append(inl[inside].mean())
                rout.append(inl[~inside].mean())
                din.append(inl[inside].sum() / mA.sum())
                dout.append(inl[~inside].sum() / (~mA).sum())
            if not rin and not blind:
                continue
            order = np.array(rin) < np.array(rout)
            per_clip[seq] = {"pairs": len(rin), "pairs_without_matches_inside": blind,
                             "ratio_inside": _r(np.mean(rin)) if rin else None,
                             "ratio_outside": _r(np.mean(rout)) if rin else None,
                             "density_inside": _r(np.mean(din), 6) if rin else None,
                             "density_outside": _r(np.mean(dout), 6) if rin else None,
                             "ordered": _r(order.mean()) if rin else None,
                             # a pair without matches on the object counts as a coin flip
                             "ordered_all": _r((order.sum() + 0.5 * blind) / (len(rin) + blind))}
        vals = [v for v in per_clip.values() if v["ratio_inside"] is not None]
        out["configs"][label] = {
            "backend": name, "delta": delta, "clips": per_clip,
            "mean_ratio_inside": _r(np.mean([v["ratio_inside"] for v in vals])),
            "mean_ratio_outside": _r(np.mean([v["ratio_outside"] for v in vals])),
            "mean_ordered": _r(np.mean([v["ordered"] for v in vals])),
            "mean_ordered_all": _r(np.mean([v["ordered_all"] for v in per_clip.values()])),
            "clips_without_any_matches_inside": [c for c, v in per_clip.items()
                                                 if v["ratio_inside"] is None],
            "matches_per_pair": _r(np.mean(nmatch)),
            "pairs_per_second": _r(len(secs) / sum(secs)),
            "image": f"max side {max_side}"}
    return out


def _r(v, nd=4):
    if v is None:
        return None
    return round(float(v), nd)


def table(res) -> str:
    lines = ["| backend | KITTI rot err (deg) | KITTI t err (deg) | KITTI pairs/s | synth median px"
             " | synth outliers >3px | pairs F inliers (sacre/toronto) | DAVIS ordered, d3 |",
             "|---|---|---|---|---|---|---|---|"]
    names = set()
    for sec in ("kitti", "synth"):
        names |= set(res.get(sec, {}).get("backends", {}))
    for n in sorted(names):
        k = res.get("kitti", {}).get("backends", {}).get(n, {})
        def worst(key):
            vals = [p[key] for p in k["pairs"].values()] if k else []
            return None if not vals else (None if None in vals else max(vals))
        rot, te = worst("rot_err_deg"), worst("t_err_deg")
        s = res.get("synth", {}).get("backends", {}).get(n, {})
        pr = res.get("pairs", {})
        inl = "/".join(str(pr.get(sc, {}).get(n, {}).get("inliers_F_2px", "-"))
                       for sc in ("sacre_coeur", "toronto"))
        dv = res.get("davis", {}).get("configs", {}).get(f"{n} d3", {})
        lines.append(f"| {n} | {rot} | {te} | {k.get('pairs_per_second')} | "
                     f"{s.get('median_reproj_px')} | {s.get('outliers_gt3px')} | {inl} | "
                     f"{dv.get('mean_ordered_all')} |")
    return "\n".join(lines)


def main(argv=None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "match.json")
    ap.add_argument("--skip", nargs="*", default=[], choices=["kitti", "synth", "pairs", "davis"])
    args = ap.parse_args(argv)
    names = backends()
    res = {"backends": sorted(names), "roma": "used" if "roma" in names else
           "not run: needs romatch and DSHGS_ROMA_WEIGHTS/DSHGS_DINOV2_WEIGHTS"}
    if "kitti" not in args.skip:
        res["kitti"] = bench_kitti(names)
    if "synth" not in args.skip:
        res["synth"] = bench_synth(names)
    if "pairs" not in args.skip:
        res["pairs"] = bench_pairs(names)
    if "davis" not in args.skip:
        configs = {f"{n} d3": (n, c, 3) for n, c in names.items()}
        configs.update({f"dense d{d}": ("dense", {}, d) for d in (2, 5, 10)})
        res["davis"] = bench_davis(configs)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1))
    print(table(res))
    print(f"wrote {args.out}", file=sys.stderr)
    return args.out


if __name__ == "__main__":
    main()
