"""The report's matplotlib figures, drawn with the Agg canvas (no display, no global
pyplot state), returned as PNG bytes."""
from __future__ import annotations

import io as _io
import math

import numpy as np

VERDICT_COLOURS = {"dynamic": "#d32f2f", "static": "#1976d2", "undecided": "#9e9e9e"}
STAGE_COLOURS = {"05_static": "#1976d2", "06_dynamic": "#d32f2f"}


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def to_png(fig) -> bytes:
    buf = _io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


# --------------------------------------------------------------------------- curves
X_KEYS = ("step", "steps", "iter", "iters", "iteration", "iterations", "epoch", "x")


def _numeric_list(v) -> bool:
    return isinstance(v, list) and len(v) > 0 and all(
        isinstance(a, (int, float)) and not isinstance(a, bool) or a is None for a in v)


def parse_curves(obj) -> dict[str, tuple[list, list]]:
    """Named series {name: (x, y)} from a curves.json in any of the shapes stages write:
    {"step": [...], "loss": [...], ...}; {"loss": {"step": [...], "value": [...]}};
    [{"step": s, "loss": l, ...}, ...]; or any of these under "curves"/"history"/"log"."""
    if isinstance(obj, dict):
        for k in ("curves", "history", "log", "records"):
            if k in obj and isinstance(obj[k], (dict, list)):
                inner = parse_curves(obj[k])
                if inner:
                    return inner
    out: dict[str, tuple[list, list]] = {}
    if isinstance(obj, list) and obj and all(isinstance(r, dict) for r in obj):
        keys = []
        for r in obj:
            keys += [k for k in r if k not in keys]
        xk = next((k for k in X_KEYS if k in keys), None)
        for k in keys:
            if k == xk:
                continue
            pts = [(r.get(xk, i) if xk else i, r.get(k)) for i, r in enumerate(obj)]
            pts = [(x, y) for x, y in pts if _num(x) and _num(y)]
            if pts:
                out[k] = ([p[0] for p in pts], [p[1] for p in pts])
        return out
    if not isinstance(obj, dict):
        return out
    xk = next((k for k in X_KEYS if _numeric_list(obj.get(k))), None)
    for k, v in obj.items():
        if k == xk:
            continue
        if _numeric_list(v):
            x = obj[xk] if xk and len(obj[xk]) == len(v) else list(range(len(v)))
            pts = [(a, b) for a, b in zip(x, v) if _num(a) and _num(b)]
            if pts:
                out[k] = ([p[0] for p in pts], [p[1] for p in pts])
        elif isinstance(v, dict):
            ys = next((v[n] for n in ("value", "values", "y") if _numeric_list(v.get(n))), None)
            xs = next((v[n] for n in X_KEYS if _numeric_list(v.get(n))), None)
            if ys is not None:
                xs = xs if xs is not None and len(xs) == len(ys) else list(range(len(ys)))
                pts = [(a, b) for a, b in zip(xs, ys) if _num(a) and _num(b)]
                if pts:
                    out[k] = ([p[0] for p in pts], [p[1] for p in pts])
    return out


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def plot_curves(curves: dict[str, dict[str, tuple[list, list]]]) -> bytes | None:
    """Loss (log scale) and PSNR against step, one line per stage and series.
    curves: {stage: parse_curves(...)}. None when no series is a loss or a PSNR."""
    loss = {(st, n): c for st, cs in curves.items() for n, c in cs.items() if "loss" in n.lower()}
    psnr = {(st, n): c for st, cs in curves.items() for n, c in cs.items() if "psnr" in n.lower()}
    if not loss and not psnr:
        return None
    fig = _figure(10, 3.6)
    axes = fig.subplots(1, 2)
    for ax, series, title in ((axes[0], loss, "loss"), (axes[1], psnr, "PSNR (dB)")):
        for (st, name), (x, y) in series.items():
            ax.plot(x, y, label=f"{st} {name}", lw=1.3, color=STAGE_COLOURS.get(st) if len(series) <= 2 else None)
        if title == "loss" and series and all(v > 0 for _, (_, y) in series.items() for v in y):
            ax.set_yscale("log")
        ax.set_title(title if series else f"{title}: not logged")
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        if series:
            ax.legend(fontsize=8)
    fig.tight_layout()
    return to_png(fig)


# --------------------------------------------------------------------------- classification
def plot_densities(instances: list[dict], tau: float | None, key: str = "density_rel") -> bytes | None:
    """Each instance's density (key, log scale) as a dot coloured by verdict, with the τ line."""
    rows = [r for r in instances if isinstance(r, dict) and _num(r.get(key))]
    if not rows and key != "density":
        return plot_densities(instances, tau, "density")
    if not rows:
        return None
    rows.sort(key=lambda r: r[key])
    fig = _figure(8, 3.4)
    ax = fig.subplots()
    vals = np.array([r[key] for r in rows], float)
    floor = max(vals[vals > 0].min() / 10 if (vals > 0).any() else 1e-6, 1e-9)
    for verdict, colour in VERDICT_COLOURS.items():
        idx = [i for i, r in enumerate(rows) if r.get("verdict", "undecided") == verdict]
        if idx:
            ax.scatter(idx, np.maximum(vals[idx], floor), c=colour, s=22, label=f"{verdict} ({len(idx)})")
    if tau is not None and tau > 0:
        ax.axhline(tau, color="k", ls="--", lw=1, label=f"τ = {tau:g}")
    ax.set_yscale("log")
    ax.set_xlabel("instance (sorted by density)")
    ax.set_ylabel(key)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return to_png(fig)


# --------------------------------------------------------------------------- timings
def plot_timings(rows: list[tuple[str, float | None, float | None]]) -> bytes | None:
    """Horizontal bars: wall seconds and peak RSS (MiB) per stage."""
    rows = [r for r in rows if r[1] is not None or r[2] is not None]
    if not rows:
        return None
    fig = _figure(10, 0.45 * len(rows) + 1.2)
    ax_t, ax_m = fig.subplots(1, 2, sharey=True)
    names = [r[0] for r in rows]
    y = np.arange(len(rows))
    ax_t.barh(y, [r[1] or 0 for r in rows], color="#455a64")
    ax_m.barh(y, [r[2] or 0 for r in rows], color="#8d6e63")
    ax_t.set_yticks(y, names)
    ax_t.invert_yaxis()
    ax_t.set_xlabel("wall seconds")
    ax_m.set_xlabel("peak RSS (MiB)")
    for ax in (ax_t, ax_m):
        ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    return to_png(fig)


# --------------------------------------------------------------------------- cameras
def plot_pose_refinement(frames: dict) -> bytes | None:
    """05's camera refinement per frame (metrics.json pose_refinement.frames): how far each
    camera moved (rotation in degrees, translation in scene units), trained cameras and
    those fitted afterwards (held out / interpolated) apart."""
    rows = sorted((int(k), v) for k, v in (frames or {}).items()
                  if isinstance(v, dict) and _num(v.get("rotation_deg")) and _num(v.get("translation")))
    if not rows:
        return None
    fig = _figure(10, 2.8)
    ax_r, ax_t = fig.subplots(1, 2)
    for how, marker, colour in (("trained", "o", "#1976d2"), ("fitted", "s", "#f57c00")):
        sel = [(i, v) for i, v in rows if v.get("how") == how]
        if not sel:
            continue
        x = [i for i, _ in sel]
        ax_r.plot(x, [v["rotation_deg"] for _, v in sel], marker, ms=4, color=colour, label=how)
        ax_t.plot(x, [v["translation"] for _, v in sel], marker, ms=4, color=colour, label=how)
    ax_r.set_title("camera correction: rotation (deg)")
    ax_t.set_title("camera correction: translation (scene units)")
    for ax in (ax_r, ax_t):
        ax.set_xlabel("frame")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return to_png(fig)


# --------------------------------------------------------------------------- evaluation
def plot_per_frame(per_frame: dict) -> bytes | None:
    """Per-frame masks J and render/background PSNR from evaluate()'s per_frame lists."""
    def series(k):
        v = per_frame.get(k) or []
        return [(i, y) for i, y in enumerate(v) if _num(y)]

    j = series("J")
    ps = {k: series(k) for k in ("render_psnr", "background_psnr")}
    ps = {k: v for k, v in ps.items() if v}
    if not j and not ps:
        return None
    fig = _figure(10, 3.0)
    ax_j, ax_p = fig.subplots(1, 2)
    if j:
        ax_j.plot([a for a, _ in j], [b for _, b in j], "o-", ms=3, color="#d32f2f")
        ax_j.set_ylim(0, 1.02)
    ax_j.set_title("masks J per frame" if j else "masks J: no ground truth")
    for k, v in ps.items():
        ax_p.plot([a for a, _ in v], [b for _, b in v], "o-", ms=3, label=k.replace("_", " "))
    ax_p.set_title("PSNR per frame (dB)" if ps else "PSNR: not computed")
    if ps:
        ax_p.legend(fontsize=8)
    for ax in (ax_j, ax_p):
        ax.set_xlabel("frame")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return to_png(fig)
