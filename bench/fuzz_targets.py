"""The readers bench/fuzz.py mutates the input of: one `Target` per format the project reads.

A target builds a small VALID input under a folder (`make`), says which of its files may be
mutated, calls the project's real reader on it (`read`), and states what a correct result
is (`check`, raising AssertionError when the result is wrong). Mutations come from
fuzz_mutate.py (bytes, file-system entries, JSON/YAML trees, number text) plus a few
format-specific ones here (huge declared sizes, wrong dtypes/shapes, NaN/Inf).
"""
from __future__ import annotations

import io as _pyio
import json
import os
import shutil
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

import fuzz_mutate as M

REPO = Path(__file__).resolve().parents[1]
PIPELINE = REPO / "pipeline.yaml"


@dataclass
class Inputs:
    """A built input: `source` is what the reader is pointed at, `files` the files a
    mutation may pick from, `info` what check() needs to know (expected counts...)."""
    root: Path
    source: Path
    files: list[Path]
    info: dict = field(default_factory=dict)


@dataclass
class Target:
    name: str
    make: Callable[[Path, Any], Inputs]
    read: Callable[[Inputs], Any]
    check: Callable[[Any, Inputs], None]
    mutators: list[str]
    special: dict[str, Callable[[Inputs, Path, Any], str]] = field(default_factory=dict)
    tree: tuple[Callable, Callable] | None = None  # (parse bytes -> tree, dump tree -> bytes)
    writes_store: bool = False  # the reader runs the source step into Inputs.root / "art"
    error_names: tuple[str, ...] = ()  # names any error may cite instead of the mutated file


BYTES = list(M.BYTE_MUTATORS)
FS = list(M.FS_MUTATORS)


# --------------------------------------------------------------------------- shared pieces

def _rand_image(rng, h=24, w=32, kind=None):
    """(array as written by cv2, extension) of a random small image of a random kind."""
    kind = kind or rng.choice(["rgb8", "rgb8", "gray8", "rgba8", "rgb16", "jpg"])
    top = 65536 if kind == "rgb16" else 256
    dtype = np.uint16 if kind == "rgb16" else np.uint8
    ch = {"gray8": None, "rgba8": 4}.get(kind, 3)
    shape = (h, w) if ch is None else (h, w, ch)
    img = rng.integers(0, top, shape, dtype=dtype)
    return img, ".jpg" if kind == "jpg" else ".png"


def _write_cv2(path: Path, img) -> Path:
    import cv2

    assert cv2.imwrite(str(path), img), path
    return path


def write_frames(folder: Path, rng, n=3, h=24, w=32, kind=None) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    kind = kind or rng.choice(["rgb8", "rgb16", "jpg", "gray8", "rgba8"])
    out = []
    for i in range(n):
        img, ext = _rand_image(rng, h, w, kind)
        out.append(_write_cv2(folder / f"{i:05d}{ext}", img))
    return out


def check_image(img, shape_hw=None, channels=3, dtype=np.uint8):
    assert isinstance(img, np.ndarray), type(img)
    assert img.dtype == dtype, img.dtype
    if channels:
        assert img.ndim == 3 and img.shape[2] == channels, img.shape
    else:
        assert img.ndim == 2, img.shape
    assert img.shape[0] > 0 and img.shape[1] > 0
    if shape_hw is not None:
        assert img.shape[:2] == tuple(shape_hw), (img.shape, shape_hw)


def _finite(a, what):
    a = np.asarray(a)
    assert np.issubdtype(a.dtype, np.number), (what, a.dtype)
    assert np.all(np.isfinite(a)), f"{what} holds non-finite values"


def _pipeline():
    """The real pipeline.yaml, loaded once per worker (resolve() does not modify it)."""
    global _PIPE
    try:
        return _PIPE
    except NameError:
        from dshgs.pipeline import load_pipeline

        _PIPE = load_pipeline(PIPELINE)
        return _PIPE


def run_source_step(source: Path, art: Path):
    """What `dshgs run SOURCE --until source` does: plan (opens and validates the source)
    and execute into the store `art`."""
    from dshgs.pipeline import Store, execute, plan

    store = Store(art)
    p, src = plan(_pipeline(), str(source), store, name="fuzz", until="source")
    execute(p, src, store, progress=False)
    return p


def check_source_artifact(p, inp: Inputs, min_frames=2):
    from dshgs.io import read_json

    art = inp.root / "art" / "fuzz" / "00_source"
    keys = [d for d in art.iterdir() if not d.name.startswith(".")]
    assert len(keys) == 1, keys
    folder = keys[0]
    frames = sorted((folder / "frames").glob("*.png"))
    meta = read_json(folder / "source.json")
    assert len(frames) == meta["num_frames"] >= min_frames, (len(frames), meta["num_frames"])
    expected = inp.info.get("skipped_expected", [])
    if "frames" in inp.info:
        removed = inp.info.get("removed")
        if removed is not None and removed.endswith((".png", ".jpg")):
            expected = expected + [removed]
        want = inp.info["frames"] - (removed is not None)
        assert len(frames) == want, (len(frames), want)
    for name in expected:
        skipped = [s["file"] for s in meta.get("skipped", [])]
        assert any(name in s for s in skipped), f"{name!r} left out but not named in source.json {skipped}"
    return meta


# --------------------------------------------------------------------------- images

def _make_image(root: Path, rng) -> Inputs:
    root.mkdir(parents=True, exist_ok=True)
    img, ext = _rand_image(rng)
    f = _write_cv2(root / f"img{ext}", img)
    return Inputs(root, f, [f], {"hw": img.shape[:2]})


def _read_image(inp: Inputs):
    from dshgs import io

    return io.read_image(inp.source), io.read_mask(inp.source), io.read_rgba(inp.source)


def _check_image(res, inp: Inputs):
    rgb, mask, rgba = res
    check_image(rgb)
    check_image(rgba, rgb.shape[:2], channels=4)
    check_image(mask, rgb.shape[:2], channels=0, dtype=bool)


def _huge_image(inp: Inputs, victim: Path, rng) -> str:
    data = victim.read_bytes()
    victim.write_bytes(M.png_huge(data, rng) if data[:4] == b"\x89PNG" else M.jpeg_huge(data, rng))
    return "huge declared size"


IMAGE = Target("image", _make_image, _read_image, _check_image, BYTES + FS + ["huge"] * 3,
               special={"huge": _huge_image})


# --------------------------------------------------------------------------- frames folder source

JUNK = [("notes.txt", "file"), ("thumbs.db", "file"), ("depth.exr", "exr"), ("sub", "dir"),
        ("y.png", "dir"), ("z.png", "dangling"), ("f.png", "fifo"), ("clip.mp4", "file"),
        ("00009.tiff", "file"), (".DS_Store", "file"), ("w.jpg", "devzero")]


def _make_frames(root: Path, rng) -> Inputs:
    files = write_frames(root / "src", rng, n=int(rng.integers(2, 5)))
    return Inputs(root, root / "src", files, {"frames": len(files)})


def _junk_entry(inp: Inputs, victim: Path, rng) -> str:
    """Add entries that are not frames: they must be named in a warning and source.json."""
    folder = inp.source if inp.source.is_dir() else inp.source.parent
    if (folder / "frames").is_dir():
        folder = folder / "frames"
    picks = rng.choice(len(JUNK), size=int(rng.integers(1, 4)), replace=False)
    names = []
    for k in picks:
        name, kind = JUNK[int(k)]
        p = folder / name
        if kind == "file":
            p.write_bytes(b"not a frame\n")
        elif kind == "exr":
            from dshgs import io

            io.write_exr(p, {"Z": np.zeros((4, 4), np.float32)})
        elif kind == "dir":
            p.mkdir()
        elif kind == "dangling":
            p.symlink_to(folder / "missing-target.png")
        elif kind == "fifo":
            os.mkfifo(p)
        elif kind == "devzero":
            p.symlink_to("/dev/zero")
        if not name.startswith("."):
            names.append(name)
    inp.info["skipped_expected"] = names
    return f"junk entries {names}"


def _odd_name(inp: Inputs, victim: Path, rng) -> str:
    """Rename a frame (or the source folder itself) to an odd but legal name."""
    stem = M.odd_name(rng)
    if rng.random() < 0.5 and inp.source.is_dir():
        new = inp.source.with_name(stem)
        inp.source.rename(new)
        inp.files = [new / f.relative_to(inp.source) for f in inp.files]
        inp.source = new
    else:
        new = victim.with_name(stem + victim.suffix)
        victim.rename(new)
        inp.files = [new if f == victim else f for f in inp.files]
        if inp.source == victim:  # a video: the source itself
            inp.source = new
    inp.info["renamed"] = stem
    return f"renamed to {stem!r}"


def _read_frames(inp: Inputs):
    return run_source_step(inp.source, inp.root / "art")


def _check_frames(p, inp: Inputs):
    check_source_artifact(p, inp)


FRAMES = Target("frames_source", _make_frames, _read_frames, _check_frames,
                BYTES + FS + ["huge", "huge", "junk", "junk", "junk", "odd_name", "odd_name"],
                special={"huge": _huge_image, "junk": _junk_entry, "odd_name": _odd_name}, writes_store=True)


# --------------------------------------------------------------------------- video

def _make_video(root: Path, rng) -> Inputs:
    import cv2

    root.mkdir(parents=True, exist_ok=True)
    ext, fourcc = [(".mp4", "mp4v"), (".avi", "MJPG")][int(rng.integers(0, 2))]
    f = root / f"clip{ext}"
    n = int(rng.integers(3, 7))
    w = cv2.VideoWriter(str(f), cv2.VideoWriter_fourcc(*fourcc), 10, (32, 24))
    assert w.isOpened()
    for i in range(n):
        w.write(rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))
    w.release()
    return Inputs(root, f, [f], {"frames_written": n})


def _huge_video(inp: Inputs, victim: Path, rng) -> str:
    victim.write_bytes(M.jpeg_huge(victim.read_bytes(), rng))  # MJPG frames carry SOF markers
    return "huge declared frame size"


def _check_video(p, inp: Inputs):
    meta = check_source_artifact(p, inp)
    assert meta["num_frames"] <= inp.info["frames_written"], meta


def _read_video(inp: Inputs):
    return run_source_step(inp.source, inp.root / "art")


VIDEO = Target("video_source", _make_video, _read_video, _check_video, BYTES + FS + ["huge", "huge", "odd_name"],
               special={"huge": _huge_video, "odd_name": _odd_name}, writes_store=True)


# --------------------------------------------------------------------------- scene layout (ground truth)

def _make_scene(root: Path, rng) -> Inputs:
    from dshgs import io

    s = root / "scene"
    frames = write_frames(s / "frames", rng, n=3, kind="rgb8")
    masks, bgs = [], []
    for f in frames:
        m = rng.random((24, 32)) < 0.3
        masks.append(s / "masks" / f"{f.stem}.png")
        io.write_mask(masks[-1], m)
        bgs.append(s / "background" / f"{f.stem}.png")
        io.write_image(bgs[-1], rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))
    K = [[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]
    cams = {"width": 32, "height": 24, "fps": 10, "K": K,
            "frames": [{"file": f"frames/{f.name}", "world_to_camera": np.eye(4).tolist()} for f in frames]}
    io.write_json(s / "cameras.json", cams)
    files = [s / "cameras.json"] * 4 + masks + bgs  # cameras.json is mutated most often
    return Inputs(root, s, files, {"n": 3})


def _read_scene(inp: Inputs):
    from dshgs.sources import load_ground_truth

    gt = load_ground_truth(inp.source)
    masks = [gt.read_mask(i) for i in range(gt.num_frames)]
    bgs = [gt.read_background(i) for i in range(gt.num_frames)]
    return gt, masks, bgs


def _check_scene(res, inp: Inputs):
    gt, masks, bgs = res
    hw = (gt.height, gt.width)
    for m in masks:
        if m is not None:
            check_image(m, hw, channels=0, dtype=bool)
    for b in bgs:
        if b is not None:
            check_image(b, hw)
    if gt.K is not None:
        _finite(gt.K, "K")
        assert gt.K.shape == (3, 3) and gt.K[0, 0] > 0 and gt.K[1, 1] > 0, gt.K
    for T in gt.world_to_camera or []:
        if T is not None:
            _finite(T, "world_to_camera")
            assert T.shape == (4, 4)


SCENE = Target("scene_ground_truth", _make_scene, _read_scene, _check_scene,
               BYTES + FS + ["tree"] * 12, tree=(lambda b: json.loads(b), M.dump_json))


# --------------------------------------------------------------------------- DAVIS tree

def _make_davis(root: Path, rng) -> Inputs:
    from dshgs import io

    seq = root / "DAVIS" / "JPEGImages" / "480p" / "bear"
    frames = write_frames(seq, rng, n=3, kind="jpg")
    ann = root / "DAVIS" / "Annotations" / "480p" / "bear"
    masks = []
    for f in frames:
        masks.append(ann / f"{f.stem}.png")
        io.write_mask(masks[-1], rng.random((24, 32)) < 0.3)
    return Inputs(root, seq, frames + masks, {"n": 3})


def _read_davis(inp: Inputs):
    from dshgs.sources import load_ground_truth, open_source

    src = open_source(inp.source)
    frames = [src.read_frame(i) for i in range(src.num_frames)]
    gt = load_ground_truth(inp.source)
    masks = [gt.read_mask(i) for i in range(gt.num_frames)]
    return src, frames, masks


def _check_davis(res, inp: Inputs):
    src, frames, masks = res
    assert src.kind == "davis", src.kind
    for f in frames:
        check_image(f, (src.height, src.width))
    for m in masks:
        if m is not None:
            check_image(m, (src.height, src.width), channels=0, dtype=bool)


DAVIS = Target("davis_tree", _make_davis, _read_davis, _check_davis, BYTES + FS + ["huge"],
               special={"huge": _huge_image})


# --------------------------------------------------------------------------- Waymo text files

def _fmt(values) -> str:
    return "\n".join(f"{v:.9g}" for v in np.ravel(values)) + "\n"


def _make_waymo(root: Path, rng) -> Inputs:
    s = root / "waymo"
    for d in ("images", "intrinsics", "extrinsics", "ego_pose"):
        (s / d).mkdir(parents=True)
    images = []
    for t in range(3):
        img, _ = _rand_image(rng, kind="rgb8")
        images.append(_write_cv2(s / "images" / f"{t:03d}_0.jpg", img))
        pose = np.eye(4)
        pose[:3, 3] = [t * 1.0, 0.1 * t, 0.0]
        (s / "ego_pose" / f"{t:03d}.txt").write_text(_fmt(pose))
    (s / "intrinsics" / "0.txt").write_text(_fmt([30, 30, 16, 12, 0.01, 0, 0, 0, 0]))
    ext = np.eye(4)
    ext[:3, 3] = [1.5, 0, 2.0]
    (s / "extrinsics" / "0.txt").write_text(_fmt(ext))
    txt = [s / "intrinsics" / "0.txt", s / "extrinsics" / "0.txt", *sorted((s / "ego_pose").glob("*.txt"))]
    return Inputs(root, s, txt * 2 + images, {})


def _numbers(inp: Inputs, victim: Path, rng) -> str:
    text, op = M.mutate_numbers(victim.read_text(errors="replace"), rng)
    victim.write_text(text)
    return f"numbers: {op}"


def _read_waymo(inp: Inputs):
    from dshgs.sources import open_source

    src = open_source(inp.source)
    return src, [src.read_frame(i) for i in range(src.num_frames)]


def _check_waymo(res, inp: Inputs):
    src, frames = res
    _finite(src.K, "K")
    assert src.K[0, 0] > 0 and src.K[1, 1] > 0, src.K
    for T in src.world_to_camera:
        _finite(T, "world_to_camera")
    for f in frames:
        check_image(f, (src.height, src.width))


WAYMO = Target("waymo_text", _make_waymo, _read_waymo, _check_waymo,
               BYTES + FS + ["numbers"] * 14, special={"numbers": _numbers})


# --------------------------------------------------------------------------- pipeline.yaml and --set

def _make_yaml(root: Path, rng) -> Inputs:
    d = root / "cfg"
    d.mkdir(parents=True)
    os.symlink(REPO / "stages", d / "stages")
    shutil.copy(PIPELINE, d / "pipeline.yaml")
    return Inputs(root, d / "pipeline.yaml", [d / "pipeline.yaml"], {})


YAML_SPECIALS = [
    # an alias bomb: 9 levels of 10 -> 10^9 leaves if anything expands it
    "a0: &a0 [x,x,x,x,x,x,x,x,x,x]\n" + "".join(
        f"a{i}: &a{i} [*a{i - 1},*a{i - 1},*a{i - 1},*a{i - 1},*a{i - 1},*a{i - 1},*a{i - 1},*a{i - 1},"
        f"*a{i - 1},*a{i - 1}]\n" for i in range(1, 9)),
    "stages: &s {01_sam2: *s}\n",
    "!!python/object/apply:os.system ['echo pwned']\n",
    "version: 1\nversion: 2\n",
    "\t- tab indented\n",
    "stages:\n  01_sam2:\n    needs: [source]\n    params: {points_per_side: 1e999}\n",
    "source: {max_side: 99999999999999999999999999}\n",
    "source: {max_side: .nan}\n",
    "source: {stride: 0}\n",
    "source: {end: -3}\n",
    "datasets: {x: {path: [1, 2]}}\n",
    "datasets: {'../..': {path: /}}\n",
    "profiles: {cpu: {05_static: {iterations: -1}}}\n",
    "default_profile: nope\n",
    "%YAML 9.9\n---\na: 1\n",
    "--- !!binary aGVsbG8=\n",
    "\x00\x01\x02",
    "key: 'unterminated\n",
    "[" * 5000 + "]" * 5000 + "\n",
]


def _yaml_special(inp: Inputs, victim: Path, rng) -> str:
    text = YAML_SPECIALS[int(rng.integers(0, len(YAML_SPECIALS)))]
    if rng.random() < 0.5:  # added to the real file (keys after it) or replacing it
        text = PIPELINE.read_text() + "\n" + text
    victim.write_text(text)
    return f"yaml special {text[-50:]!r}"


def _yaml_tree(inp: Inputs, victim: Path, rng) -> str:
    import yaml

    tree = yaml.safe_load(victim.read_text())
    stage_keys = ["01_sam2", "02_roma", "03_classify", "04_sfm", "05_static", "06_dynamic", "source", "nope"]
    new, desc = M.mutate_tree(tree, rng, extra_values=stage_keys)
    victim.write_text(yaml.safe_dump(new))
    return desc


def _read_yaml(inp: Inputs):
    return _resolve_all(_load_yaml(inp.source), [])


def _load_yaml(path: Path):
    from dshgs.pipeline import load_pipeline

    return load_pipeline(path)


def _resolve_all(pipe, sets):
    """Every profile resolved, every stage keyed and the source options built, as `plan`
    does before anything runs."""
    from dshgs.pipeline.store import make_key
    from dshgs.sources import SourceOptions

    out = {}
    for prof in pipe.profiles:
        params = pipe.resolve(profile=prof, sets=sets)
        SourceOptions(**{k: v for k, v in params["source"].items() if v is not None}).validate()
        out[prof] = {name: make_key(name, spec.module.code_hash, spec.module.version, params[name], {})
                     for name, spec in pipe.stages.items()}
    return out


def _check_resolved(res, inp: Inputs):
    assert res and all(len(v) == 6 for v in res.values()), res


YAML = Target("pipeline_yaml", _make_yaml, _read_yaml, _check_resolved,
              BYTES + FS + ["tree"] * 12 + ["yaml_special"] * 6,
              special={"tree": _yaml_tree, "yaml_special": _yaml_special})

SET_VALUES = ["1e999", ".nan", "-.inf", ".inf", "[1, 2]", "{a: 1}", "&a [*a]", "!!binary aGVsbG8=",
              "!!python/object:os.system", "null", "~", "'", '"', "\x00", "9" * 400, "-" + "9" * 30,
              "0x1F", "1_000", "yes", "no", "on", "true", "3.5", "-1", "0", "2", "480", "", " ", "a" * 5000,
              "[[[[[[[[[[", "{", "2001-01-01", "&x 3", "*x", "!!set {a, b}", "!!omap [a: 1]", "1e-400",
              "classical", "auto", "hybrid", "all4d", "sam2", "ünï", "\u202e", "10:30", "0o17", "+5"]


def _make_set(root: Path, rng) -> Inputs:
    root.mkdir(parents=True, exist_ok=True)
    return Inputs(root, root, [], {})


def _set_items(inp: Inputs, victim, rng) -> str:
    pipe = _pipeline()
    stages = list(pipe.stages) + [s.split("_", 1)[1] for s in pipe.stages] + ["source", "nope", "", "05_STATIC"]
    items = []
    for _ in range(int(rng.integers(1, 4))):
        stage = stages[int(rng.integers(0, len(stages)))]
        try:
            full = pipe.stage_name(stage)
            keys = list(pipe.stages[full].module.params) if full in pipe.stages else ["start", "end", "stride",
                                                                                         "max_side", "camera"]
        except Exception:  # an unknown stage: any key
            keys = ["iterations"]
        keys = keys + ["nope", ""]
        key = keys[int(rng.integers(0, len(keys)))]
        value = SET_VALUES[int(rng.integers(0, len(SET_VALUES)))]
        form = rng.choice(["ok", "ok", "ok", "noeq", "nodot", "spaces"])
        item = {"ok": f"{stage}.{key}={value}", "noeq": f"{stage}.{key}", "nodot": f"{stage}{key}={value}",
                "spaces": f" {stage} . {key} = {value} "}[str(form)]
        items.append(item)
    inp.info["sets"] = items
    return f"--set {items!r:.120}"


def _read_set(inp: Inputs):
    return _resolve_all(_pipeline(), inp.info["sets"])


SETS = Target("set_values", _make_set, _read_set, _check_resolved, ["set"] * 10,
              special={"set": _set_items}, error_names=("--set",))


# --------------------------------------------------------------------------- 04_sfm cameras.json / normalization.json

def _make_sfm_json(root: Path, rng) -> Inputs:
    from dshgs import io

    d = root / "04_sfm"
    poses = [np.eye(4).tolist(), None, np.eye(4).tolist()]
    io.write_json(d / "cameras.json", {"width": 32, "height": 24, "K": [[30, 0, 16], [0, 30, 12], [0, 0, 1]],
                                       "frames": [{"file": f"{i:05d}.png", "world_to_camera": T}
                                                  for i, T in enumerate(poses)]})
    io.write_json(d / "normalization.json", {"center": [0.1, 0.2, 3.0], "scale": 0.5})
    return Inputs(root, d, [d / "cameras.json", d / "normalization.json"], {"n": 3})


def _read_sfm_json(inp: Inputs):
    from dshgs.train.cameras import load_cameras, read_normalization

    norm = read_normalization(inp.source / "normalization.json")
    return norm, load_cameras(inp.source / "cameras.json", norm, 3)


def _check_sfm_json(res, inp: Inputs):
    norm, cams = res
    _finite(norm.center, "center")
    assert norm.scale > 0 and np.isfinite(norm.scale)
    assert cams.width > 0 and cams.height > 0, (cams.width, cams.height)
    _finite(cams.viewmats.numpy(), "viewmats")
    _finite(cams.Ks.numpy(), "Ks")
    assert float(cams.Ks[0, 0, 0]) > 0 and float(cams.Ks[0, 1, 1]) > 0, cams.Ks[0]
    assert all(0 <= i < 3 for i in cams.frame_ids)


SFM_JSON = Target("sfm_cameras_json", _make_sfm_json, _read_sfm_json, _check_sfm_json,
                  BYTES + FS + ["tree"] * 14, tree=(lambda b: json.loads(b), M.dump_json))


# --------------------------------------------------------------------------- 02_roma pair NPZ

def _pair_arrays(rng, n=None):
    n = int(rng.integers(0, 40)) if n is None else n
    return {"ptsA": (rng.random((n, 2)) * 30).astype(np.float32), "ptsB": (rng.random((n, 2)) * 30).astype(np.float32),
            "certainty": rng.random(n).astype(np.float32), "i": np.int64(0), "j": np.int64(1)}


def _save_npz(path: Path, arrays):
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def _make_pairs(root: Path, rng) -> Inputs:
    d = root / "02_roma" / "pairs"
    d.mkdir(parents=True)
    files = []
    for i in range(2):
        a = _pair_arrays(rng)
        a["i"], a["j"] = np.int64(i), np.int64(i + 1)
        files.append(d / f"{i:05d}_{i + 1:05d}.npz")
        _save_npz(files[-1], a)
    return Inputs(root, root / "02_roma", files, {})


BAD_ARRAYS = [np.zeros((3, 3), np.float32), np.zeros((3,), np.float32), np.zeros((3, 2), np.int8),
              np.array([["a", "b"]]), np.zeros((3, 2), np.complex64), np.full((3, 2), np.nan, np.float32),
              np.full((3, 2), np.inf, np.float32), np.zeros((0,), np.float64), np.float32(1.5),
              np.zeros((2, 2, 2), np.float32), np.array(True), np.zeros((5, 2), np.float16),
              np.array([-1]), np.int64(-5), np.int64(2 ** 40), np.zeros((3, 2), np.uint64),
              np.array(b"bytes"), np.zeros((3, 2), ">f4")]


def _npz_struct(inp: Inputs, victim: Path, rng) -> str:
    """Rewrite the NPZ with one array of a wrong dtype/shape, non-finite, or missing."""
    with np.load(victim, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    key = list(arrays)[int(rng.integers(0, len(arrays)))]
    op = rng.choice(["bad", "bad", "bad", "drop", "length", "nan"])
    if op == "drop":
        del arrays[key]
    elif op == "length" and arrays[key].ndim:
        arrays[key] = arrays[key][: max(0, len(arrays[key]) - 1)]
    elif op == "nan" and np.issubdtype(arrays[key].dtype, np.floating) and arrays[key].size:
        arrays[key] = arrays[key].copy()
        arrays[key].flat[int(rng.integers(0, arrays[key].size))] = [np.nan, np.inf, -np.inf][int(rng.integers(0, 3))]
    else:
        arrays[key] = BAD_ARRAYS[int(rng.integers(0, len(BAD_ARRAYS)))]
    _save_npz(victim, arrays)
    return f"npz {op} {key}"


def _npy_header_huge(npy: bytes, rng) -> bytes:
    """A .npy member whose header declares a huge shape, data unchanged."""
    import ast

    if not npy.startswith(b"\x93NUMPY"):
        return npy
    major = npy[6]
    hl_size = 2 if major == 1 else 4
    hl = int.from_bytes(npy[8:8 + hl_size], "little")
    header = ast.literal_eval(npy[8 + hl_size:8 + hl_size + hl].decode("latin1"))
    shape = [(10 ** 12, 2), (2 ** 31, 2), (10 ** 6, 10 ** 6), (3_000_000_000,), (-1, 2)][int(rng.integers(0, 5))]
    header["shape"] = tuple(shape[: max(1, len(header["shape"]))]) if header["shape"] else ()
    text = repr(header).encode("latin1")
    text = text + b" " * ((64 - (8 + hl_size + len(text) + 1) % 64) % 64) + b"\n"
    return npy[:8] + len(text).to_bytes(hl_size, "little") + text + npy[8 + hl_size + hl:]


def _npz_huge(inp: Inputs, victim: Path, rng) -> str:
    import zipfile

    with zipfile.ZipFile(victim) as z:
        members = {n: z.read(n) for n in z.namelist()}
    name = list(members)[int(rng.integers(0, len(members)))]
    members[name] = _npy_header_huge(members[name], rng)
    with zipfile.ZipFile(victim, "w", zipfile.ZIP_DEFLATED) as z:
        for n, b in members.items():
            z.writestr(n, b)
    return f"npz huge shape in {name}"


def _read_pairs(inp: Inputs):
    from dshgs.artifacts import read_pairs
    from dshgs.match.pairs import read_pair

    return read_pairs(inp.source), [read_pair(f) for f in sorted((inp.source / "pairs").glob("*.npz"))]


def _check_pairs(res, inp: Inputs):
    pairs, singles = res
    for p in pairs + [{"ptsA": r.ptsA, "ptsB": r.ptsB, "certainty": r.certainty, "i": i, "j": j}
                      for r, i, j in singles]:
        a, b, c = np.asarray(p["ptsA"]), np.asarray(p["ptsB"]), p["certainty"]
        assert a.ndim == 2 and a.shape[1] == 2 and a.shape == b.shape, (a.shape, b.shape)
        assert np.issubdtype(a.dtype, np.floating) and np.issubdtype(b.dtype, np.floating), (a.dtype, b.dtype)
        _finite(a, "ptsA")
        _finite(b, "ptsB")
        if c is not None:
            c = np.asarray(c)
            assert c.shape == (len(a),), c.shape
            _finite(c, "certainty")
        assert isinstance(p["i"], int) and isinstance(p["j"], int) and 0 <= p["i"] < p["j"], (p["i"], p["j"])


PAIRS = Target("npz_pairs", _make_pairs, _read_pairs, _check_pairs,
               BYTES + FS + ["npz_struct"] * 14 + ["npz_huge"] * 4,
               special={"npz_struct": _npz_struct, "npz_huge": _npz_huge})


# --------------------------------------------------------------------------- 01_sam2 EXR id maps

def _make_idmaps(root: Path, rng) -> Inputs:
    from dshgs import io

    d = root / "01_sam2" / "masks"
    files = []
    for t in range(2):
        files.append(d / f"{t:05d}.exr")
        io.write_exr(files[-1], {"id": rng.integers(0, 5, (24, 32)).astype(np.uint32),
                                 "score": rng.random((24, 32)).astype(np.float32)})
    return Inputs(root, root / "01_sam2", files, {})


def _exr_struct(inp: Inputs, victim: Path, rng) -> str:
    from dshgs import io

    op = rng.choice(["float_id", "half_id", "no_id", "nan_score", "shape", "extra"])
    ids = rng.integers(0, 5, (24, 32)).astype(np.uint32)
    score = rng.random((24, 32)).astype(np.float32)
    ch = {"id": ids, "score": score}
    if op == "float_id":
        ch["id"] = ids.astype(np.float32)
        ch["id"][0, 0] = np.nan
    elif op == "half_id":
        ch["id"] = ids.astype(np.float16)
    elif op == "no_id":
        del ch["id"]
    elif op == "nan_score":
        ch["score"][3, 3] = np.inf
    elif op == "shape":
        ch = {"id": np.zeros((7, 5), np.uint32), "score": np.zeros((7, 5), np.float32)}
    else:
        ch["Z"] = np.zeros((24, 32), np.float16)
    victim.unlink()
    io.write_exr(victim, ch)
    return f"exr {op}"


def _exr_huge(inp: Inputs, victim: Path, rng) -> str:
    """Declare a huge dataWindow/displayWindow in the EXR header."""
    data = bytearray(victim.read_bytes())
    for attr in (b"dataWindow\x00box2i\x00", b"displayWindow\x00box2i\x00"):
        i = data.find(attr)
        if i >= 0:
            j = i + len(attr) + 4  # after the attribute size
            xmax, ymax = [(2 ** 30, 2 ** 30), (100_000, 100_000), (-5, -5), (2 ** 31 - 1, 0)][int(rng.integers(0, 4))]
            data[j:j + 16] = struct.pack("<iiii", 0, 0, xmax, ymax)
    victim.write_bytes(bytes(data))
    return "exr huge window"


def _read_idmaps(inp: Inputs):
    from dshgs import io
    from dshgs.artifacts import read_id_maps

    maps = read_id_maps(inp.source)
    floats = [io.check_finite(io.read_exr(f), f) for f in sorted((inp.source / "masks").glob("*.exr"))]
    return maps, floats


def _check_idmaps(res, inp: Inputs):
    maps, floats = res
    assert maps and all(m.dtype == np.uint32 and m.ndim == 2 for m in maps)
    assert len({m.shape for m in maps}) == 1, [m.shape for m in maps]
    for ch in floats:
        for a in ch.values():
            if np.issubdtype(a.dtype, np.floating):
                _finite(a, "exr channel")


IDMAPS = Target("exr_id_maps", _make_idmaps, _read_idmaps, _check_idmaps,
                BYTES + FS + ["exr_struct"] * 8 + ["exr_huge"] * 4,
                special={"exr_struct": _exr_struct, "exr_huge": _exr_huge})


# --------------------------------------------------------------------------- 05_static PLY and checkpoint

def _model(rng, n=None, degree=None):
    import torch

    from dshgs.gaussians.model import GaussianModel
    from dshgs.raster.sh import num_sh_bases

    n = int(rng.integers(1, 20)) if n is None else n
    degree = int(rng.integers(0, 2)) if degree is None else degree
    g = torch.Generator().manual_seed(int(rng.integers(0, 2 ** 31)))
    p = {"means": torch.randn(n, 3, generator=g), "quats": torch.randn(n, 4, generator=g),
         "scales": torch.randn(n, 3, generator=g) - 3, "opacities": torch.randn(n, generator=g),
         "sh0": torch.randn(n, 1, 3, generator=g), "shN": torch.randn(n, num_sh_bases(degree) - 1, 3, generator=g)}
    return GaussianModel(p, degree)


def _make_ply(root: Path, rng) -> Inputs:
    from dshgs.gaussians.ply import save_ply

    d = root / "05_static"
    ply = save_ply(d / "static.ply", _model(rng))
    return Inputs(root, ply, [ply], {})


def _ply_header(inp: Inputs, victim: Path, rng) -> str:
    data = victim.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header, body = data[:end].decode("ascii"), data[end:]
    op = rng.choice(["count_huge", "count_neg", "count_word", "count_more", "type", "format", "list",
                     "nan", "ascii", "ascii_junk", "big_endian", "drop_prop", "no_end"])
    lines = header.splitlines()
    vi = next(i for i, l in enumerate(lines) if l.startswith("element vertex"))
    n = int(lines[vi].split()[2])
    if op == "count_huge":
        lines[vi] = f"element vertex {[10 ** 12, 2 ** 31, 2 ** 63][int(rng.integers(0, 3))]}"
    elif op == "count_neg":
        lines[vi] = "element vertex -4"
    elif op == "count_word":
        lines[vi] = "element vertex many"
    elif op == "count_more":
        lines[vi] = f"element vertex {n + 3}"
    elif op == "type":
        k = int(rng.integers(vi + 1, len(lines) - 1))
        lines[k] = lines[k].replace("float", "quaternion")
    elif op == "format":
        lines[1] = "format binary_middle_endian 1.0"
    elif op == "list":
        lines.insert(vi + 1, "property list uchar int vertex_indices")
    elif op == "nan":
        arr = np.frombuffer(body, "<f4").copy()
        arr[int(rng.integers(0, arr.size))] = [np.nan, np.inf][int(rng.integers(0, 2))]
        body = arr.tobytes()
    elif op in ("ascii", "ascii_junk"):
        lines[1] = "format ascii 1.0"
        arr = np.frombuffer(body, "<f4").reshape(n, -1)
        text = "\n".join(" ".join(f"{v:.6g}" for v in row) for row in arr) + "\n"
        if op == "ascii_junk":
            text = text.replace(" ", " x ", 1)
        body = text.encode()
    elif op == "big_endian":
        lines[1] = "format binary_big_endian 1.0"  # the data stays little endian: wrong values, finite or not
    elif op == "drop_prop":
        k = int(rng.integers(vi + 1, len(lines) - 1))
        del lines[k]
    elif op == "no_end":
        lines = lines[:-1]
    victim.write_bytes(("\n".join(lines) + "\n").encode() + body)
    return f"ply {op}"


def _read_ply(inp: Inputs):
    from dshgs.gaussians.ply import load_ply

    return load_ply(inp.source)


def _check_model(model, inp: Inputs):
    n = model.params["means"].shape[0]
    for k, v in model.params.items():
        assert v.shape[0] == n, (k, v.shape)
        _finite(v.detach().numpy(), k)


PLY = Target("ply", _make_ply, _read_ply, _check_model, BYTES + FS + ["ply_header"] * 16,
             special={"ply_header": _ply_header})


def _static_blob(rng):
    return {"model": _model(rng).state(), "normalization": {"center": [0.0, 0.0, 0.0], "scale": 1.0},
            "frame": "normalised", "step": 10, "config": {"background": "black"}, "frame_ids": [0, 1]}


def _make_static(root: Path, rng) -> Inputs:
    import torch

    from dshgs.gaussians.ply import save_ply

    d = root / "05_static"
    d.mkdir(parents=True)
    torch.save(_static_blob(rng), d / "checkpoint.pt")
    save_ply(d / "static.ply", _model(rng))
    return Inputs(root, d, [d / "checkpoint.pt"] * 3 + [d / "static.ply"], {})


def _ckpt_struct(inp: Inputs, victim: Path, rng) -> str:
    import torch

    blob = _static_blob(rng)
    op = rng.choice(["model_list", "params_none", "missing_param", "shape", "nan", "dtype", "degree",
                     "background", "not_dict", "frame", "str_tensor", "normalization"])
    params = blob["model"]["params"]
    if op == "model_list":
        blob["model"] = [1, 2]
    elif op == "params_none":
        blob["model"]["params"] = None
    elif op == "missing_param":
        del params[list(params)[int(rng.integers(0, len(params)))]]
    elif op == "shape":
        params["means"] = torch.zeros(params["means"].shape[0] + 2, 3)
    elif op == "nan":
        k = list(params)[int(rng.integers(0, len(params)))]
        if params[k].numel():
            params[k].view(-1)[0] = float("nan")
    elif op == "dtype":
        params["quats"] = params["quats"].to(torch.int32)
    elif op == "degree":
        blob["model"]["max_sh_degree"] = 7
    elif op == "background":
        blob["config"] = "white"
    elif op == "not_dict":
        blob = torch.zeros(3)
    elif op == "frame":
        blob["frame"] = ["normalised"]
    elif op == "str_tensor":
        params["sh0"] = "tensor"
    elif op == "normalization":
        blob["normalization"] = {"center": "x"}
    torch.save(blob, victim)
    return f"checkpoint {op}"


def _read_static(inp: Inputs):
    from dshgs.gaussians4d.static_layer import load_static
    from dshgs.train.cameras import Normalization

    return load_static(inp.source, Normalization(np.zeros(3), 1.0))


def _check_static(loaded, inp: Inputs):
    layer = loaded.layer
    n = layer.means.shape[0]
    for name in ("means", "log_scales", "quats", "opacity_logits", "sh"):
        v = getattr(layer, name)
        assert v.shape[0] == n, (name, v.shape)
        _finite(v.numpy(), name)
    assert layer.means.shape == (n, 3) and layer.quats.shape == (n, 4)


STATIC = Target("static_checkpoint", _make_static, _read_static, _check_static,
                BYTES + FS + ["ckpt_struct"] * 14, special={"ckpt_struct": _ckpt_struct})


# --------------------------------------------------------------------------- 04_sfm COLMAP binary model

COLMAP_TXT = {
    "cameras.txt": "1 PINHOLE 32 24 30 30 16 12\n",
    "images.txt": "1 1 0 0 0 0 0 0 1 00000.png\n10 12 1 20 10 2\n2 1 0 0 0 0.1 0 0 1 00001.png\n10 12 1 20 10 2\n",
    "points3D.txt": "1 0 0 5 255 0 0 0.5 1 0 2 0\n2 1 1 5 0 255 0 0.5 1 1 2 1\n",
}


def _make_colmap(root: Path, rng) -> Inputs:
    import pycolmap

    txt = root / "txt"
    txt.mkdir(parents=True)
    for name, text in COLMAP_TXT.items():
        (txt / name).write_text(text)
    sparse = root / "04_sfm" / "sparse"
    sparse.mkdir(parents=True)
    pycolmap.Reconstruction(str(txt)).write(str(sparse))
    files = sorted(sparse.glob("*.bin"))
    return Inputs(root, sparse, files, {})


def _colmap_huge(inp: Inputs, victim: Path, rng) -> str:
    """Declare a huge element count (the uint64 every COLMAP .bin starts with)."""
    data = victim.read_bytes()
    n = [2 ** 40, 2 ** 63, 2 ** 64 - 1, 10 ** 9][int(rng.integers(0, 4))]
    victim.write_bytes(struct.pack("<Q", n) + data[8:])
    return f"colmap count {n}"


def _read_colmap(inp: Inputs):
    from dshgs.artifacts import read_points

    return read_points(inp.source)


def _check_colmap(res, inp: Inputs):
    xyz, rgb = res
    assert xyz.ndim == 2 and xyz.shape[1] == 3 and rgb.shape == xyz.shape and rgb.dtype == np.uint8
    _finite(xyz, "xyz")


COLMAP = Target("colmap_binary", _make_colmap, _read_colmap, _check_colmap, BYTES + FS + ["colmap_huge"] * 4,
                special={"colmap_huge": _colmap_huge})


# --------------------------------------------------------------------------- store manifests

def _make_manifest(root: Path, rng) -> Inputs:
    """A finished source artifact in a store, made by the real runner."""
    write_frames(root / "src", rng, n=2, kind="rgb8")
    run_source_step(root / "src", root / "art")
    stage = root / "art" / "fuzz" / "00_source"
    key = next(d for d in stage.iterdir() if not d.name.startswith("."))
    files = [key / "manifest.json"] * 3 + [root / "art" / "fuzz" / "latest.json"]
    return Inputs(root, root / "src", files, {"key": key.name})


def _read_manifest(inp: Inputs):
    """`dshgs status` and a re-run: plan (reads latest.json, manifests, verifies) then execute."""
    from dshgs.pipeline import Store

    store = Store(inp.root / "art")
    p = run_source_step(inp.source, inp.root / "art")
    return store.verify("fuzz", "00_source", inp.info["key"]), store.read_latest("fuzz"), p


def _check_manifest(res, inp: Inputs):
    problems, latest, p = res
    assert problems == [], problems  # the run re-made (or found sound) the artifact


MANIFEST = Target("store_manifest", _make_manifest, _read_manifest, _check_manifest,
                  BYTES + FS + ["tree"] * 12, tree=(lambda b: json.loads(b), M.dump_json), writes_store=True)


TARGETS = {t.name: t for t in (IMAGE, FRAMES, VIDEO, SCENE, DAVIS, WAYMO, YAML, SETS, SFM_JSON, PAIRS,
                               IDMAPS, PLY, STATIC, COLMAP, MANIFEST)}
