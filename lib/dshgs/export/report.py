"""report.html: the one page a person reads instead of the logs.

    write_report(out_dir, plan, store, evaluate=True) -> out_dir / "report.html"

Sections: overview (headline counts), warnings (degenerate cases the stages logged),
the input beside its decomposition for sampled frames, the dynamic-instance decision
(densities against τ), camera poses, the Gaussian stages' loss/PSNR curves, timings and
peak memory per stage, metrics against ground truth (when the source has it) and the
videos. Every section works with whatever exists and says "stage X has not run" where its
input is missing; a section that fails to draw says so on the page instead of failing the
export. Images are inline (base64), so the page is one self-contained file; the videos are
linked beside it (videos/*.mp4).

`out_dir` is the export being written (masks/, background/, ... and summary.json already
there); artifacts not exported (densities.png, trajectory.png, curves.json, logs) are read
from the store.
"""
from __future__ import annotations

import datetime as _dt
import logging
import re
import socket
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .. import artifacts
from ..pipeline.runner import Plan
from ..pipeline.store import Store
from . import plots
from .locate import artifact_of, list_images, manifest_of, not_run_reason, read_json_or_none, source_dir
from .html import Raw, esc, fmt, img_array, img_data, img_file, missing, page, section, table

log = logging.getLogger("dshgs.export")
SAMPLED_FRAMES = 4
MAX_INSTANCE_ROWS = 40
MAX_LOG_WARNINGS = 15  # per stage
MAX_LISTED = 8  # unknown instances / flagged notes listed one by one before a summary line
# words in a stage's notes that mark a degenerate or degraded case worth a warning
NOTE_WORDS = re.compile(r"degenerate|unusable|guess|fallback|falls back|fewer than|too few|failed|"
                        r"no model|skipp|fundamental|not registered|unregistered", re.I)
NORMAL_SFM_MODES = {"incremental", "global", "colmap", "glomap", "sfm", "normal", "mapper"}


@dataclass
class _Report:
    out: Path
    p: Plan
    store: Store
    warnings: list[tuple[str, str]] = field(default_factory=list)

    def art(self, stage: str) -> Path | None:
        return artifact_of(self.p, self.store, stage)

    def man(self, stage: str) -> dict:
        return manifest_of(self.p, self.store, stage) or {}

    def warn(self, stage: str, text: str) -> None:
        self.warnings.append((stage, text))

    def in_pipeline(self, stage: str) -> bool:
        return any(s.name == stage for s in self.p.steps)


def write_report(out_dir: Path, p: Plan, store: Store, evaluate: bool = True) -> Path:
    """Write out_dir/report.html for plan `p`; return its path.

    evaluate: score the export against the source's ground truth when it has some
    (see dshgs.export.scoring)."""
    out_dir = Path(out_dir)
    r = _Report(out_dir, p, store)
    builders = [
        ("decomposition", "Input and decomposition", _decomposition),
        ("classify", "Dynamic instances (01_sam2, 02_roma, 03_classify)", _classify),
        ("sfm", "Camera poses (04_sfm)", _sfm),
        ("training", "Gaussian training (05_static, 06_dynamic)", _training),
        ("timings", "Timings and peak memory per stage", _timings),
        ("eval", "Metrics against ground truth", lambda rr: _evaluation(rr, evaluate)),
        ("videos", "Videos", _videos),
    ]
    built = []
    for sid, title, fn in builders:
        try:
            body = fn(r)
        except Exception as e:  # one broken artifact must not cost the whole report
            log.warning(f"report: section {title!r} failed: {type(e).__name__}: {e}")
            r.warn("report", f"section '{title}' could not be drawn: {type(e).__name__}: {e}")
            body = missing(f"this section could not be drawn: {type(e).__name__}: {e}")
        built.append(section(sid, title, body))
    _log_warnings(r)
    overview = section("overview", "Overview", _overview(r))
    warnings = section("warnings", f"Warnings ({len(r.warnings)})", _warnings_html(r))
    nav = [("overview", "Overview"), ("warnings", "Warnings")] + [(s, t.split(" (")[0]) for s, t, _ in builders]
    head = (f"<h1>dshgs report: {esc(p.dataset)}</h1><div class=\"meta\">source {esc(p.source_path)} · "
            f"profile {esc(p.profile)}" + (f" · --set {esc(' '.join(p.sets))}" if p.sets else "")
            + f" · generated {esc(_dt.datetime.now().strftime('%Y-%m-%d %H:%M:%S'))} on {esc(socket.gethostname())}"
            + (f" · dshgs {esc(_version())}" if _version() else "") + "</div>")
    html_text = page(f"dshgs report: {p.dataset}", head, nav, [overview, warnings] + built)
    path = out_dir / "report.html"
    tmp = path.with_name(".report.html.tmp")
    tmp.write_text(html_text, encoding="utf-8")
    tmp.replace(path)
    return path


def _version() -> str:
    try:
        from .. import __version__

        return str(__version__)
    except ImportError:
        return ""


# --------------------------------------------------------------------------- overview
def _overview(r: _Report) -> str:
    summary = read_json_or_none(r.out / "summary.json") or {}
    c = summary.get("counts") or {}
    rows = [
        ["frames", fmt(c.get("frames")), "ingested source frames"],
        ["instances", fmt(c.get("instances")), "instance tracks (01_sam2)"],
        ["dynamic objects", fmt(c.get("dynamic_objects")), "instances classified dynamic (03_classify)"],
        ["mask frames", fmt(c.get("masks")), "exported masks/ (03_classify)"],
        ["registered frames", f"{fmt(c.get('registered_frames'))} / {fmt(c.get('frames'))}", "04_sfm"],
        ["static Gaussians", fmt(c.get("static_gaussians")), "static.ply (05_static)"],
        ["dynamic Gaussians", fmt(c.get("dynamic_gaussians")), "dynamic.npz (06_dynamic)"],
        ["PSNR (dB)", fmt(c.get("psnr"), 2), "training views, final render"],
    ]
    done = [s.name for s in r.p.steps if s.cached]
    todo = [f"{s.name} ({s.reason})" for s in r.p.steps if not s.cached]
    parts = [table(["count", "value", "from"], rows)]
    parts.append(f"<p>Stages done: {esc(', '.join(done) or 'none')}.</p>")
    if todo:
        parts.append(f"<p>Stages that have not run: {esc('; '.join(todo))}.</p>")
    exported = summary.get("exported") or {}
    miss = summary.get("missing") or {}
    if miss:
        ex_rows = [[k, v, ""] for k, v in exported.items()] + [[k, "absent", v] for k, v in miss.items()]
        parts.append("<h3>Export contents</h3>" + table(["item", "from", "why absent"], ex_rows))
    elif exported:
        parts.append("<h3>Export contents</h3>" + table(["item", "from"], [[k, v] for k, v in exported.items()]))
    return "\n".join(parts)


def _warnings_html(r: _Report) -> str:
    if not r.warnings:
        return '<p class="ok">No warnings: no stage logged a degenerate case.</p>'
    items = "".join(f'<li><b>{esc(st)}</b>: <span class="w">{esc(t)}</span></li>' for st, t in r.warnings)
    return f'<ul class="warn">{items}</ul>'


def _log_warnings(r: _Report) -> None:
    """WARNING/ERROR lines of each stage's log.txt."""
    for s in r.p.steps:
        art = r.art(s.name)
        if art is None or not (art / "log.txt").is_file():
            continue
        try:
            lines = (art / "log.txt").read_text(errors="replace").splitlines()
        except OSError:
            continue
        hits = [ln for ln in lines if " WARNING " in ln or " ERROR " in ln]
        for ln in hits[:MAX_LOG_WARNINGS]:
            text = ln.split(" WARNING ", 1)[-1] if " WARNING " in ln else ln.split(" ERROR ", 1)[-1]
            r.warn(s.name, f"log: {text}")
        if len(hits) > MAX_LOG_WARNINGS:
            r.warn(s.name, f"log: {len(hits) - MAX_LOG_WARNINGS} more warnings in {art / 'log.txt'}")


# --------------------------------------------------------------------------- decomposition
def sample_indices(n: int, k: int = SAMPLED_FRAMES) -> list[int]:
    """k frame indices spread evenly over 0..n-1 (first and last included)."""
    if n <= 0:
        return []
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, min(k, n))})


def _match(files: list[Path], frame: Path, i: int, n: int) -> Path | None:
    """The file of `files` for source frame `frame` (index i of n): by stem, else by index
    when the counts agree."""
    for f in files:
        if f.stem == frame.stem:
            return f
    return files[i] if len(files) == n else None


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: cannot be read as an image")
    return img[:, :, ::-1]


def overlay_mask(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The frame with dynamic pixels tinted red and the mask outline drawn (uint8 RGB)."""
    if mask.shape != rgb.shape[:2]:
        mask = cv2.resize(mask.astype(np.uint8), (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_NEAREST) > 0
    out = rgb.astype(np.float32)
    red = np.array([255, 40, 40], np.float32)
    out[mask] = 0.45 * out[mask] + 0.55 * red
    out = out.astype(np.uint8)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, (255, 255, 0), 1)
    return out


def over_checkerboard(rgba: np.ndarray, cell: int = 8) -> np.ndarray:
    """An RGBA uint8 layer composited over a grey checkerboard (transparent stays visible)."""
    h, w = rgba.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    board = np.where(((yy // cell) + (xx // cell)) % 2 == 0, 200, 150).astype(np.float32)[..., None]
    a = rgba[..., 3:4].astype(np.float32) / 255
    return (rgba[..., :3].astype(np.float32) * a + board * (1 - a) + 0.5).astype(np.uint8)


def _decomposition(r: _Report) -> str:
    src = source_dir(r.p, r.store)
    frames = list_images(src / "frames") if src else []
    if not frames:
        return missing("stage source has not run: no ingested frames")
    summary = read_json_or_none(r.out / "summary.json") or {}
    why_missing = summary.get("missing") or {}
    n = len(frames)
    layers = {k: list_images(r.out / k) for k in ("masks", "background", "foreground", "render")}
    for k, files in layers.items():
        if files and len(files) != n:
            r.warn("export", f"{k}/ has {len(files)} images for {n} input frames")
    fg_absent = ("nothing moves: 06_dynamic wrote no foreground layer"
                 if r.art("06_dynamic") is not None else why_missing.get("foreground"))

    def cell(kind: str, i: int) -> str:
        frame = frames[i]
        if kind == "input":
            return img_array(_read_rgb(frame), f"input {frame.stem}")
        f = _match(layers[kind], frame, i, n)
        if f is None:
            if layers[kind]:
                return missing(f"no {kind} image for frame {frame.stem}")
            why = fg_absent if kind == "foreground" else why_missing.get(kind)
            return missing(why or f"no {kind}")
        if kind == "masks":
            mask = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            return img_array(overlay_mask(_read_rgb(frame), mask >= 128), f"mask {frame.stem}")
        if kind == "foreground":
            rgba = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if rgba.ndim == 3 and rgba.shape[2] == 4:
                return img_array(over_checkerboard(rgba[:, :, [2, 1, 0, 3]]), f"foreground {frame.stem}")
        return img_array(_read_rgb(f), f"{kind} {frame.stem}")

    kinds = [("input", "input"), ("masks", "dynamic mask (03)"), ("background", "background"),
             ("foreground", "foreground (RGBA)"), ("render", "render")]
    rows = []
    for i in sample_indices(n):
        rows.append([f"frame {frames[i].stem}"] + [Raw(cell(k, i)) for k, _ in kinds])
    note = (f"<p class=\"small\">{len(rows)} of {n} frames. Mask overlay: dynamic pixels red, outline yellow. "
            "Foreground over a checkerboard (transparent = checkerboard).</p>")
    return note + table([""] + [t for _, t in kinds], rows, cls="grid")


# --------------------------------------------------------------------------- classification
def _classify(r: _Report) -> str:
    parts = []
    a01, a02, a03 = r.art("01_sam2"), r.art("02_roma"), r.art("03_classify")
    # 01: instance masks
    parts.append("<h3>Instance masks (01_sam2)</h3>")
    if a01 is None:
        parts.append(missing(not_run_reason(r.p, "01_sam2")))
    else:
        d = artifacts.describe_masks(a01)
        backend = d["backend"]
        parts.append(f"<p>backend <b>{esc(backend or 'n/a')}</b>, {fmt(d['instances'])} instances.</p>")
        if backend and not str(backend).lower().startswith("sam2"):
            r.warn("01_sam2", f"instance masks from the '{backend}' backend, not SAM2 (the paper's): configure "
                              "SAM2 weights (stages/01_sam2/README.md) for the paper's masks")
        if d["contact_sheet"] is not None:
            parts.append(img_file(d["contact_sheet"], "01_sam2 contact sheet", max_width=1200))
    # 02: matches
    parts.append("<h3>Matches (02_roma)</h3>")
    if a02 is None:
        parts.append(missing(not_run_reason(r.p, "02_roma")))
    else:
        d = artifacts.describe_matches(a02)
        backend = d["backend"]
        parts.append(f"<p>backend <b>{esc(backend or 'n/a')}</b>, {d['pairs']} pairs"
                     + (f", delta {esc(d['delta'])}, stride {esc(d['stride'])}" if d["delta"] is not None else "")
                     + ".</p>")
        if backend and str(backend).lower() != "roma":
            r.warn("02_roma", f"matches from the '{backend}' matcher, not RoMa (the paper's): configure RoMa "
                              "weights (stages/02_roma/README.md) for the paper's matches")
        if d["picture"] is not None:
            parts.append(img_file(d["picture"], "02_roma matches", max_width=1200))
    # 03: densities against tau
    parts.append("<h3>Densities against τ (03_classify)</h3>")
    if a03 is None:
        parts.append(missing(not_run_reason(r.p, "03_classify")))
        return "\n".join(parts)
    d = artifacts.describe_classify(a03)
    params = {**d["params"], **(r.man("03_classify").get("params") or {})}
    tau = params.get("tau_density")
    instances, crit = d["instances"], d["criterion"]
    parts.append(f"<p>criterion <b>{esc(crit or 'density')}</b>, τ (tau_density) = <b>{fmt(tau, 4)}</b>"
                 + (f", tau_ratio = {fmt(params.get('tau_ratio'), 3)}" if "tau_ratio" in params else "")
                 + f"; {sum(x.get('verdict') == 'dynamic' for x in instances)} of {len(instances)} instances dynamic.</p>")
    if d["picture"] is not None:
        parts.append(img_file(d["picture"], "03_classify densities", max_width=1200))
    else:
        png = plots.plot_densities(instances, tau if isinstance(tau, (int, float)) else None)
        parts.append(img_data(png, "image/png", "densities", cls="plot") if png else
                     missing("03_classify wrote no densities.png and scores.json has no densities"))
    if instances:
        ordered = sorted(instances, key=lambda x: (x.get("density_rel") if isinstance(x.get("density_rel"), (int, float))
                                                   else x.get("density") if isinstance(x.get("density"), (int, float)) else 0))
        cols = ["id", "formed_by", "verdict", "decided_by", "density", "density_rel", "ratio", "pairs_used", "matches",
                "consistent", "bias_hit", "why"]
        text = ("why", "verdict", "formed_by", "decided_by")
        rows = [[fmt(x.get(c), 4) if c not in text else (x.get(c) or "") for c in cols]
                for x in ordered[:MAX_INSTANCE_ROWS]]
        parts.append(table(cols, rows))
        if len(ordered) > MAX_INSTANCE_ROWS:
            parts.append(f"<p class=\"small\">{len(ordered) - MAX_INSTANCE_ROWS} more instances in scores.json.</p>")
        n = {v: sum(x.get("verdict") == v for x in instances) for v in ("dynamic", "static", "undecided")}
        parts.append(f"<p>{n['dynamic']} dynamic, {n['static']} static, <b>{n['undecided']} undecided</b> "
                     "(too few matches to judge, written as static: no evidence is not motion).</p>")
    else:
        parts.append(missing("scores.json lists no instances"))
    flagged = [n for n in d["notes"] if NOTE_WORDS.search(n)]
    for note in flagged[:MAX_LISTED]:
        r.warn("03_classify", note)
    if len(flagged) > MAX_LISTED:
        r.warn("03_classify", f"{len(flagged) - MAX_LISTED} more such notes in scores.json")
    models = d["pair_models"]
    if models:
        hom, bad = models.count("homography"), models.count("unusable")
        parts.append(f"<p>pair models: " + ", ".join(f"{m} {models.count(m)}" for m in sorted(set(map(str, models)))) + "</p>")
        if hom:
            r.warn("03_classify", f"{hom} of {len(models)} pairs had degenerate camera motion (fixed camera, pure "
                                  "rotation or planar background): classified by homography residual")
        if bad:
            r.warn("03_classify", f"{bad} of {len(models)} pairs were unusable (too few matches or no model) and skipped")
    return "\n".join(parts)


# --------------------------------------------------------------------------- SfM
def _scalars(obj, prefix: str = "", depth: int = 2) -> list[list]:
    """[key, value] rows of the scalar (and short list) fields of a JSON dict."""
    rows = []
    if not isinstance(obj, dict):
        return rows
    for k, v in obj.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict) and depth > 1:
            rows += _scalars(v, name + ".", depth - 1)
        elif isinstance(v, (int, float, str, bool)) or v is None:
            rows.append([name, fmt(v, 4) if not isinstance(v, str) else v])
        elif isinstance(v, list) and len(v) <= 6 and all(isinstance(a, (int, float, str)) for a in v):
            rows.append([name, ", ".join(fmt(a, 4) if not isinstance(a, str) else a for a in v)])
        elif isinstance(v, list):
            rows.append([name, f"[{len(v)} items]"])
    return rows


def _sfm(r: _Report) -> str:
    a04 = r.art("04_sfm")
    if a04 is None:
        return missing(not_run_reason(r.p, "04_sfm"))
    parts = []
    cams = read_json_or_none(a04 / "cameras.json")
    frames = cams.get("frames", []) if isinstance(cams, dict) else []
    reg = [f for f in frames if isinstance(f, dict) and f.get("world_to_camera") is not None]
    unreg = [Path(str(f.get("file", i))).stem for i, f in enumerate(frames)
             if isinstance(f, dict) and f.get("world_to_camera") is None]
    parts.append(f"<p><b>{len(reg)} of {len(frames)}</b> frames have a camera.</p>")
    sources = [f.get("pose_source") or "sfm" for f in reg]
    guessed = [Path(str(f.get("file", i))).stem for i, f in enumerate(frames)
               if isinstance(f, dict) and f.get("world_to_camera") is not None and f.get("pose_source") == "interpolated"]
    if any(x != "sfm" for x in sources):
        parts.append("<p>pose sources: " + ", ".join(f"{k} {sources.count(k)}" for k in sorted(set(sources)))
                     + " (registered: to the model after mapping; interpolated: in time between registered "
                       "neighbours, rendered from but not trained on).</p>")
    if guessed:
        shown = ", ".join(guessed[:20]) + (f" and {len(guessed) - 20} more" if len(guessed) > 20 else "")
        r.warn("04_sfm", f"{len(guessed)} of {len(frames)} frames have only an interpolated pose: {shown}")
    weak = [Path(str(f.get("file", i))).stem for i, f in enumerate(frames)
            if isinstance(f, dict) and f.get("confidence") == "weak"]
    if weak:
        shown = ", ".join(weak[:20]) + (f" and {len(weak) - 20} more" if len(weak) > 20 else "")
        r.warn("04_sfm", f"{len(weak)} of {len(frames)} frames registered on weak support (few "
                         f"observations; cameras.json confidence 'weak'): {shown}")
    if isinstance(cams, dict) and isinstance(cams.get("K_source"), str):
        k_src = cams["K_source"]
        parts.append(f"<p>intrinsics: <b>{esc(k_src)}</b>"
                     + (f", focal {fmt(cams['K'][0][0], 1)} px" if isinstance(cams.get("K"), list) else "") + ".</p>")
        if k_src == "guessed":
            r.warn("04_sfm", "the focal length is a guess the clip could not refine (K_source 'guessed'): "
                             "give the intrinsics if you know them")
    if unreg:
        shown = ", ".join(unreg[:20]) + (f" and {len(unreg) - 20} more" if len(unreg) > 20 else "")
        parts.append(f"<p>Not registered: {esc(shown)}.</p>")
        r.warn("04_sfm", f"{len(unreg)} of {len(frames)} frames not registered (world_to_camera null): {shown}")
    if (a04 / "trajectory.png").is_file():
        parts.append(img_file(a04 / "trajectory.png", "04_sfm trajectory", max_width=900))
    else:
        parts.append(missing("04_sfm wrote no trajectory.png"))
    regj = read_json_or_none(a04 / "registration.json")
    if isinstance(regj, dict):
        mode = regj.get("mode")
        parts.append("<h3>registration.json</h3>" + table(["field", "value"], _scalars(regj)))
        if isinstance(mode, str) and mode.lower() not in NORMAL_SFM_MODES:
            r.warn("04_sfm", f"registration mode '{mode}'" + (f": {regj['reason']}" if isinstance(regj.get("reason"), str) else ""))
        for k in ("warning", "warnings", "degenerate", "fallback"):
            v = regj.get(k)
            if v:
                for w in (v if isinstance(v, list) else [v]):
                    r.warn("04_sfm", f"{k}: {w}" if not isinstance(w, str) or k != "warnings" else w)
    ver = read_json_or_none(a04 / "verify.json")
    vc = ver.get("counts") if isinstance(ver, dict) and isinstance(ver.get("counts"), dict) else None
    if vc is not None:
        parts.append(f"<h3>Multi-view verification</h3><p>regions: {fmt(vc.get('dynamic'))} dynamic, "
                     f"{fmt(vc.get('static'))} static, <b>{fmt(vc.get('undecided'))} undecided</b> (too few "
                     "tracks to judge: stage 03's verdict stands, and only positive evidence made that "
                     "dynamic).</p>")
    elif isinstance(ver, dict) and isinstance(ver.get("skipped"), str):
        parts.append(f"<h3>Multi-view verification</h3><p>skipped: {esc(ver['skipped'])}</p>")
    rigid = artifacts.describe_rigid(a04)
    if rigid:
        parts.append("<h3>Rigidity per dynamic region (rigid.json)</h3>" + table(
            ["object", "verdict", "model", "ratio to static noise", "frames fitted", "why"],
            [[o["object_id"], o["verdict"], o["model"] or "", fmt(o["ratio"], 2), o["frames"], o["why"] or ""]
             for o in rigid]))
    norm = read_json_or_none(a04 / "normalization.json")
    if isinstance(norm, dict):
        parts.append("<h3>normalization.json</h3>" + table(["field", "value"], _scalars(norm)))
    res = r.man("04_sfm").get("result") or {}
    if res:
        parts.append("<h3>stage result</h3>" + table(["field", "value"], _scalars(res)))
    return "\n".join(parts)


# --------------------------------------------------------------------------- training
def _training(r: _Report) -> str:
    parts, curves = [], {}
    for stage in ("05_static", "06_dynamic"):
        art = r.art(stage)
        if art is None:
            continue
        c = plots.parse_curves(read_json_or_none(art / "curves.json"))
        if c:
            curves[stage] = c
    png = plots.plot_curves(curves) if curves else None
    if png:
        parts.append(img_data(png, "image/png", "loss and PSNR curves", cls="plot"))
    for stage in ("05_static", "06_dynamic"):
        parts.append(f"<h3>{stage}</h3>")
        art = r.art(stage)
        if art is None:
            parts.append(missing(not_run_reason(r.p, stage)))
            continue
        if stage not in curves:
            if (art / "curves.png").is_file():
                parts.append(img_file(art / "curves.png", f"{stage} curves", max_width=1000))
            else:
                parts.append(missing(f"{stage} wrote no loss/PSNR curves (curves.json)"))
                r.warn(stage, "no loss/PSNR curves (curves.json missing or without loss/psnr series)")
        if stage == "06_dynamic" and not (art / "dynamic.npz").is_file():
            parts.append("<p>Nothing moves: 06_dynamic wrote no dynamic Gaussians (no dynamic.npz, no foreground).</p>")
        metrics = read_json_or_none(art / "metrics.json")
        rows = _scalars(metrics) if isinstance(metrics, dict) else []
        res = r.man(stage).get("result") or {}
        rows += [[f"result.{k}", v] for k, v in _scalars(res)]
        parts.append(table(["metric", "value"], rows) if rows else missing(f"{stage} wrote no metrics.json"))
        if stage == "05_static" and isinstance(metrics, dict):
            parts.append(_pose_refinement(metrics.get("pose_refinement")))
        trace = (metrics or {}).get("budget_trace") if isinstance(metrics, dict) else None
        if stage == "06_dynamic" and trace:
            parts.append("<p>The 4D Gaussian cap at each refinement: it grows when the refinement was "
                         "capped and the dynamic pixels' PSNR still gained enough.</p>")
            parts.append(table(["step", "dynamic PSNR", "gain (dB)", "capped", "Gaussians", "cap after", "grew"],
                               [[t.get("step"), fmt(t.get("psnr_dynamic"), 2), fmt(t.get("gain_db"), 2),
                                 t.get("capped"), fmt(t.get("gaussians")), fmt(t.get("cap")), t.get("grew")]
                                for t in trace]))
    return "\n".join(parts)


def _pose_refinement(pr) -> str:
    """05's refined cameras: the per-frame plot and the frames that moved most."""
    if not isinstance(pr, dict) or not pr.get("enabled"):
        return "<p>Cameras: 04_sfm's poses as they are (05_static pose_opt off).</p>"
    frames = pr.get("frames") or {}
    parts = ["<p>Cameras refined with the Gaussians (pose_opt): median rotation "
             f"{fmt(pr.get('median_rotation_deg'), 3)} deg (max {fmt(pr.get('max_rotation_deg'), 3)}), "
             f"median translation {fmt(pr.get('median_translation'), 4)} (max {fmt(pr.get('max_translation'), 4)}) "
             "scene units; 06_dynamic and the export use these cameras (05_static/cameras.json).</p>"]
    png = plots.plot_pose_refinement(frames)
    if png:
        parts.append(img_data(png, "image/png", "camera corrections per frame", cls="plot"))
    moved = sorted(((k, v) for k, v in frames.items() if isinstance(v, dict) and v.get("rotation_deg") is not None),
                   key=lambda kv: -float(kv[1]["rotation_deg"]))[:5]
    if moved:
        parts.append(table(["frame", "camera", "rotation (deg)", "translation", "static L1 before", "after"],
                           [[k, v.get("how"), fmt(v.get("rotation_deg"), 3), fmt(v.get("translation"), 4),
                             fmt(v.get("l1_before"), 4), fmt(v.get("l1_after"), 4)] for k, v in moved]))
    return "\n".join(parts)


# --------------------------------------------------------------------------- timings
def _timings(r: _Report) -> str:
    rows, bars = [], []
    total_t = 0.0
    peak = 0.0
    for s in r.p.steps:
        man = r.man(s.name) if s.cached else {}
        t, m = man.get("wall_seconds"), man.get("peak_rss_mb")
        res = man.get("result") or {}
        counts = ", ".join(f"{k}={fmt(v, 3)}" for k, v in res.items() if isinstance(v, (int, float, str, bool)))
        when = man.get("finished") or man.get("started")
        when = _dt.datetime.fromtimestamp(when).strftime("%Y-%m-%d %H:%M") if isinstance(when, (int, float)) else ""
        rows.append([s.name, "done" if s.cached else f"not run: {s.reason}", s.key, fmt(t, 1), fmt(m, 0),
                     man.get("device", ""), when, counts])
        bars.append((s.name, t, m))
        total_t += t or 0.0
        peak = max(peak, m or 0.0)
    rows.append(["total", "", "", fmt(total_t, 1), fmt(peak, 0) + " (max)", "", "", ""])
    parts = [table(["stage", "state", "key", "wall s", "peak RSS MiB", "device", "finished", "result"], rows)]
    png = plots.plot_timings(bars)
    if png:
        parts.append(img_data(png, "image/png", "timings", cls="plot"))
    parts.append("<p class=\"small\">Wall seconds and peak resident memory of the process that computed each "
                 "artifact (a cached stage shows the run that made it).</p>")
    return "\n".join(parts)


# --------------------------------------------------------------------------- evaluation
def _evaluation(r: _Report, enabled: bool) -> str:
    if not enabled:
        return missing("evaluation was not requested for this report")
    from .scoring import evaluate_export

    res, why = evaluate_export(r.out, r.p, r.store)
    if res is None:
        return missing(f"no metrics: {why}")
    m, fg, bg, rd, po = (res.get(k) or {} for k in ("masks", "foreground", "background", "render", "pose"))
    rows = [
        ["masks J (mean IoU)", fmt(m.get("J"), 4), f"{m.get('frames', 0)} frames"],
        ["masks F (boundary)", fmt(m.get("F"), 4), f"tolerance {m.get('bound_px')} px" if m.get("bound_px") else ""],
        ["foreground J (alpha > 0.5)", fmt(fg.get("J"), 4), f"{fg.get('frames', 0)} frames"],
        ["background PSNR (dB)", fmt(bg.get("psnr"), 2), f"{bg.get('frames', 0)} frames, all pixels"],
        ["background SSIM", fmt(bg.get("ssim"), 4), ""],
        ["background PSNR static (dB)", fmt(bg.get("psnr_static"), 2), "GT static pixels"],
        ["background SSIM static", fmt(bg.get("ssim_static"), 4), "GT static pixels"],
        ["background PSNR static vs input (dB)", fmt(bg.get("psnr_static_input"), 2), "GT static pixels of the frames"],
        ["render PSNR (dB)", fmt(rd.get("psnr"), 2), f"{rd.get('frames', 0)} frames"],
        ["render SSIM", fmt(rd.get("ssim"), 4), ""],
        ["pose rotation error (deg)", fmt(po.get("rot_err_deg"), 3), "mean over registered frames"],
        ["pose ATE", fmt(po.get("ate"), 5), "after Sim3 alignment, GT units"],
        ["pose ATE / trajectory length", fmt(po.get("ate_rel"), 5), ""],
        ["pose registered", f"{fmt(po.get('registered'))} / {fmt(po.get('frames'))}", ""],
    ]
    parts = [table(["metric", "value", "note"], rows)]
    png = plots.plot_per_frame(res.get("per_frame") or {})
    if png:
        parts.append(img_data(png, "image/png", "per-frame metrics", cls="plot"))
    notes = res.get("notes") or []
    if notes:
        parts.append("<p class=\"small\">" + "<br>".join(esc(n) for n in notes) + "</p>")
    parts.append(f"<p class=\"small\">Ground truth from {esc(r.p.source_path)}, aligned with the ingested frames "
                 "(the source's start/end/stride and size); <code>dshgs eval DIR --gt SCENE_DIR</code> gives the same "
                 "figures when the run kept every frame.</p>")
    return "\n".join(parts)


# --------------------------------------------------------------------------- videos
def _videos(r: _Report) -> str:
    summary = read_json_or_none(r.out / "summary.json") or {}
    info = summary.get("videos") or {}
    files = sorted((r.out / "videos").glob("*.mp4")) if (r.out / "videos").is_dir() else []
    if not files:
        return missing("no videos (no frames were exported)")
    cells = []
    novel = [f for f in files if f.stem.startswith("novel_")]
    files = [f for f in files if not f.stem.startswith("novel_")] + novel
    for f in files:
        if novel and f == novel[0]:
            cells.append('<h3>Novel views (a spiral around the input cameras; <code>dshgs render</code> makes more)</h3>')
        codec = (info.get(f.stem) or {}).get("codec")
        rel = f"videos/{f.name}"
        if codec == "h264":
            cells.append(f'<div style="display:inline-block;margin:4px"><div class="small">{esc(f.stem)}</div>'
                         f'<video controls muted loop width="320" src="{esc(rel)}"></video></div>')
        else:
            cells.append(f'<div style="display:inline-block;margin:4px"><a href="{esc(rel)}">{esc(f.name)}</a> '
                         f'<span class="small">({esc(codec or "unknown codec")}: play with VLC/mpv; '
                         'install ffmpeg for browser-playable H.264)</span></div>')
    return "\n".join(cells)
