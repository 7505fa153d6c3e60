"""The multi-view verification of stage 04 (lib/dshgs/motion/multiview/verify.py) measured: per clip, J of
stage 03's two-view masks ("before") and of the verified masks ("after") against ground
truth, with the verification's time per frame. Clips: the DAVIS dev clips and/or synth scene
folders (`dshgs synth` output, exact masks). Writes bench/results/classify_verify.json.

    .venv/bin/python bench/eval_classify_verify.py [--clips blackswan,dog] [--synth DIR ...]
        [--set verify_noise_k=5 ...] [--cache DIR]
    (a camera that does not translate is verified only with --set verify_turning=true, as in 04)
    .venv/bin/python bench/eval_classify_verify.py --store ARTIFACTS --synth DIR ...
        (scenes already run by `dshgs run DIR --artifacts ARTIFACTS --until 04_sfm`: J of 03's
        masks and of 04's final masks read from the store, with 03's and 04's wall seconds)

As the pipeline runs them: 01 classical masks, 02 dense chained matches (delta auto), 03 with
its defaults and unknown intrinsics, 04 SfM (the first pass, cached under --cache) on the
frames at 480 px with 03's masks, then the verification. SfM runs multi-threaded here (speed;
the pipeline is single-threaded deterministic for short clips).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_classify_davis import CLIPS, ROOT, data_root, upstream  # noqa: E402

from dshgs import io  # noqa: E402
from dshgs.motion.twoview import classify_sequence  # noqa: E402
from dshgs.eval.metrics import jaccard  # noqa: E402
from dshgs.sfm import reconstruct  # noqa: E402
from dshgs.sfm.reconstruction import SfmResult  # noqa: E402
from dshgs.motion.multiview.refine import verify_masks  # noqa: E402
from dshgs.params import configure  # noqa: E402
from dshgs.sfm.config import SfmConfig  # noqa: E402
from dshgs.sfm.verified import TRANSLATING_MODES, read_masks, verify_applies, write_masks  # noqa: E402


def clip_paths(clip: str) -> tuple[list[Path], list[Path]]:
    """(frames, ground-truth masks) of a DAVIS clip name or a synth scene folder."""
    p = Path(clip)
    if p.is_dir():
        return sorted((p / "frames").glob("*.png")), sorted((p / "masks").glob("*.png"))
    d = data_root() / clip
    return sorted((d / "frames").glob("*.jpg")), sorted((d / "masks").glob("*.png"))


def first_sfm(name: str, frames: list[np.ndarray], masks: list[np.ndarray], cache: Path, log
              ) -> SfmResult:
    """04's first SfM on the frames with 03's masks, cached (sparse model + poses)."""
    import pycolmap

    d = cache / f"{name}_sfm"
    H, W = frames[0].shape[:2]
    fdir = d / "frames"
    if not (d / "done.json").is_file():
        fdir.mkdir(parents=True, exist_ok=True)
        for t, f in enumerate(frames):
            io.write_image(fdir / f"{t:05d}.png", f)
        write_masks(d / "masks03", masks)
        f0 = 1.2 * max(W, H)
        camera = {"width": W, "height": H, "K": [[f0, 0, W / 2], [0, f0, H / 2], [0, 0, 1]],
                  "K_source": "guess"}
        t0 = time.perf_counter()
        res = reconstruct(sorted(fdir.glob("*.png")), camera,
                          configure(SfmConfig, deterministic="off", min_registered_fraction=0.0),
                          d / "work", d / "masks03", log)
        (d / "sparse").mkdir(exist_ok=True)
        res.reconstruction.write(str(d / "sparse"))
        (d / "done.json").write_text(json.dumps({
            "mode": res.mode, "size": list(res.size), "seconds": time.perf_counter() - t0,
            "registered": res.registration["registered"],
            "w2c": [None if T is None else T.tolist() for T in res.world_to_camera]}))
    meta = json.loads((d / "done.json").read_text())
    rec = pycolmap.Reconstruction(str(d / "sparse"))
    w2c = [None if T is None else np.asarray(T) for T in meta["w2c"]]
    return SfmResult(mode=meta["mode"], reconstruction=rec, world_to_camera=w2c,
                     frame_files=[f"frames/{t:05d}.png" for t in range(len(frames))],
                     size=tuple(meta["size"]), fps=None,
                     registration={"registered": meta["registered"], "sfm_s": meta["seconds"]})


def mean_j(masks, gts) -> tuple[float, list[float]]:
    js = []
    for m, g in zip(masks, gts):
        gt = cv2.imread(str(g), cv2.IMREAD_GRAYSCALE) > 127
        pred = cv2.resize(m.astype(np.uint8), gt.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
        js.append(jaccard(pred, gt))
    return float(np.mean(js)), js


def fp_fraction(masks, gts) -> float:
    """Share of the frame's pixels called dynamic outside the ground truth (mean over frames)."""
    out = []
    for m, g in zip(masks, gts):
        gt = cv2.imread(str(g), cv2.IMREAD_GRAYSCALE) > 127
        pred = cv2.resize(m.astype(np.uint8), gt.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
        out.append(float((pred & ~gt).mean()))
    return float(np.mean(out))


def run_clip(clip: str, cache: Path, params: SfmConfig, log) -> dict:
    from dshgs.match.delta import auto_delta
    from dshgs.masks import load_frames

    fpaths, gts = clip_paths(clip)
    name = Path(clip).name if Path(clip).is_dir() else clip
    frames = load_frames(fpaths, 480)
    delta, _, hop = auto_delta(len(frames), lambda t: frames[t])
    up = upstream(name, cache, "dense", int(delta), 480, frame_paths=fpaths, hop=hop)
    H, W = frames[0].shape[:2]
    t0 = time.perf_counter()
    done = cache / f"{name}_sfm" / "done.json"
    if done.is_file():  # 03's masks of the cached first SfM (same code, same upstream)
        first = read_masks(cache / f"{name}_sfm" / "masks03", len(frames))
    else:
        res03 = classify_sequence(list(up["ids"]), up["pairs"], None, K_known=False,
                                  frame_size=(W, H), image=lambda t: frames[t], log=log)
        first = [res03.mask(t) for t in range(len(frames))]
    t03 = time.perf_counter() - t0
    sfm = first_sfm(name, frames, first, cache, log)
    j0, js0 = mean_j(first, gts)
    row = {"frames": len(frames), "delta": int(delta), "J_before": j0,
           "fp_before": fp_fraction(first, gts), "sfm_mode": sfm.mode,
           "registered": sfm.registration["registered"], "seconds_03": t03,
           "seconds_sfm_first": sfm.registration["sfm_s"]}
    if not verify_applies(sfm.mode, params):
        row.update(J_after=j0, skipped=f"04 mode {sfm.mode} (verify_turning off)")
        return row
    t0 = time.perf_counter()
    masks, rep, timings = verify_masks(sfm, first, list(up["ids"]), up["pairs"], params, log,
                                       image=lambda t: frames[t], translating=sfm.mode in TRANSLATING_MODES)
    row.update(J_after=mean_j(masks, gts)[0], fp_after=fp_fraction(masks, gts),
               verify_seconds=time.perf_counter() - t0,
               verify_seconds_per_frame=timings["per_frame_s"], noise=rep.noise,
               counts=rep.counts,
               changed=[{k: r[k] for k in ("id", "verdict", "decided_by", "why", "tracks",
                                            "first_pass_dynamic_frac")}
                        for r in rep.rows if r["verdict"] != "undecided"
                        and (r["verdict"] == "dynamic") != (r["first_pass_dynamic_frac"] >= 0.5)])
    return row


def reverify(a01: Path, a02: Path, a03: Path, a04: Path, scene: Path, params: SfmConfig, log):
    """The verification run again with this code on a pipeline run's artifacts: 01's ids,
    02's pairs, 03's masks and 04's model (after its bundle adjustment)."""
    import pycolmap

    from dshgs.artifacts import read_id_maps, read_pairs

    ids, pairs = read_id_maps(a01), read_pairs(a02)
    first = read_masks(a03 / "masks", len(ids))
    cams = json.loads((a04 / "cameras.json").read_text())
    w2c = [None if f["world_to_camera"] is None else np.asarray(f["world_to_camera"])
           for f in cams["frames"]]
    mode = json.loads((a04 / "registration.json").read_text())["mode"]
    res = SfmResult(mode, pycolmap.Reconstruction(str(a04 / "sparse")), w2c,
                    [f["file"] for f in cams["frames"]], (cams["width"], cams["height"]), None, {})
    frames = sorted((scene / "frames").glob("*.png"))
    if not verify_applies(mode, params):
        return first, None, None
    return verify_masks(res, first, ids, pairs, params, log,
                        image=lambda t: io.read_image(frames[t]), translating=mode in TRANSLATING_MODES)


def from_store(store: Path, scene: Path, params: SfmConfig | None = None, log=None) -> dict:
    """J / false positives of 03's and 04's masks of a scene the pipeline ran (its store
    folder named like the scene), with the stages' seconds and 04's verify.json summary.
    params (an SfmConfig): the verification is run again with this code on the artifacts
    (`reverify`) and its masks are the "after"."""
    def art(stage: str) -> Path:
        done = [d for d in sorted((store / scene.name / stage).glob("*"))
                if (d / "manifest.json").is_file()]
        return max(done, key=lambda d: json.loads((d / "manifest.json").read_text())["finished"])

    a03, a04 = art("03_classify"), art("04_sfm")
    gts = sorted((scene / "masks").glob("*.png"))
    n = len(gts)
    m03, m04 = read_masks(a03 / "masks", n), read_masks(a04 / "masks", n)
    again = None
    if params is not None:
        t0 = time.perf_counter()
        m04, rep, timings = reverify(art("01_sam2"), art("02_roma"), a03, a04, scene, params, log)
        again = {"seconds": time.perf_counter() - t0, "timings_s": timings,
                 "counts": None if rep is None else rep.counts,
                 "noise": None if rep is None else rep.noise}
    man03 = json.loads((a03 / "manifest.json").read_text())
    man04 = json.loads((a04 / "manifest.json").read_text())
    ver = json.loads((a04 / "verify.json").read_text())
    reg = json.loads((a04 / "registration.json").read_text())
    return {"frames": n, "J_before": mean_j(m03, gts)[0], "J_after": mean_j(m04, gts)[0],
            "fp_before": fp_fraction(m03, gts), "fp_after": fp_fraction(m04, gts),
            "dynamic_px_before": int(sum(m.sum() for m in m03)),
            "dynamic_px_after": int(sum(m.sum() for m in m04)),
            "sfm_mode": reg["mode"], "registered": reg["registered"],
            "seconds_03": man03["wall_seconds"], "seconds_04": man04["wall_seconds"],
            "seconds_04_sfm": man04["result"].get("timings_s"),
            "verify": {**{k: ver.get(k) for k in ("skipped", "counts", "noise", "mask_change",
                                                   "kept")},
                       # timings: in verify.json before, in the manifest since 04 is reproducible
                       "timings_s": ver.get("timings_s") or
                       (man04["result"].get("timings_s") or {}).get("verify")},
            "changed": [{k: r[k] for k in ("id", "verdict", "decided_by", "why", "tracks")}
                        for r in ver.get("regions", []) if r["verdict"] != "undecided"
                        and (r["verdict"] == "dynamic") != (r["first_pass_dynamic_frac"] >= 0.5)],
            "artifacts": {"03": a03.name, "04": a04.name},
            "reverified": again}


def _write(out: dict, path: str) -> None:
    js = list(out["clips"].values())
    out["mean"] = {"J_before": float(np.mean([c["J_before"] for c in js])),
                   "J_after": float(np.mean([c["J_after"] for c in js]))}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(out, indent=1, default=float))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=",".join(CLIPS), help="DAVIS clips ('' for none)")
    ap.add_argument("--synth", nargs="*", default=[], help="synth scene folders")
    ap.add_argument("--set", nargs="*", default=[], help="verify params key=value")
    ap.add_argument("--cache", default="/tmp/dshgs_bench_classify")
    ap.add_argument("--store", default="", help="artifact store of pipeline runs (with --synth)")
    ap.add_argument("--reverify", action="store_true",
                    help="with --store: run the verification again with this code")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "classify_verify.json"))
    a = ap.parse_args()
    overrides = {}
    for kv in a.set:
        k, v = kv.split("=", 1)
        overrides[k] = json.loads(v)
    params = configure(SfmConfig, **overrides)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    log = logging.getLogger("bench")
    for name in ("dshgs.motion.twoview", "bench"):
        logging.getLogger(name).setLevel(logging.WARNING)
    clips = [c for c in a.clips.split(",") if c] + list(a.synth)
    out = {"params": dataclasses.asdict(params), "clips": {}}
    if a.store:
        clips = list(a.synth)
    for clip in clips:
        r = from_store(Path(a.store), Path(clip), params if a.reverify else None, log) \
            if a.store else \
            run_clip(clip, Path(a.cache), params, log)
        out["clips"][Path(clip).name] = r
        print(f"{Path(clip).name:16s} J {r['J_before']:.3f} -> {r['J_after']:.3f}  "
              f"fp {r['fp_before']:.4f} -> {r.get('fp_after', r['fp_before']):.4f}  "
              f"{r['sfm_mode']} {r['registered']}/{r['frames']}  "
              f"{r.get('counts', r.get('verify', {}).get('counts', {}))}", flush=True)
        _write(out, a.out)  # after every clip: a long run that is stopped keeps its clips
    _write(out, a.out)
    print(f"mean J {out['mean']['J_before']:.3f} -> {out['mean']['J_after']:.3f}")

if __name__ == "__main__":
    main()
