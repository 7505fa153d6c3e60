"""`dshgs`: the command line.

    dshgs synth courtyard --out data/demo/courtyard      # make a synthetic scene with ground truth
    dshgs run data/demo/courtyard --name demo            # run every stage (cached, resumable)
    dshgs status demo                                    # what is cached, and why not
    dshgs export demo --out out/demo                     # results in the documented layout
    dshgs eval out/demo --gt data/demo/courtyard         # metrics against ground truth
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

from .runtime import set_thread_env

# OpenMP's waiting (runtime.py): set before torch loads libgomp; a user's own setting wins
set_thread_env()

from .errors import DshgsError  # noqa: E402

DEFAULT_CONFIG = "pipeline.yaml"
LOG_LEVELS = ("debug", "info", "warning", "error")
DEFAULT_ARTIFACTS = "artifacts"


def _repo_default(name: str) -> str:
    """`pipeline.yaml`/`artifacts` in the current folder, else beside the checkout this runs
    from, else (an installed wheel) the pipeline.yaml shipped as package data."""
    if Path(name).exists():
        return name
    repo = Path(__file__).resolve().parents[2]
    if (repo / DEFAULT_CONFIG).exists():
        return str(repo / name)
    shipped = Path(__file__).resolve().parent / "pipeline_data" / DEFAULT_CONFIG
    return str(shipped) if name == DEFAULT_CONFIG and shipped.is_file() else name


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="dshgs",
        description="DS-Hybrid GS: reconstruct a monocular video and split it into a static and a "
                    "dynamic part. Stages are cached by content: re-running only computes what changed.",
        epilog="Quick start: `dshgs synth courtyard --out data/demo/courtyard && "
               "dshgs run data/demo/courtyard --name demo && dshgs export demo --out out/demo`. "
               "Help per command: dshgs COMMAND --help.",
    )
    from . import __version__

    ap.add_argument("--version", action="version", version=f"dshgs {__version__}")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    ap.add_argument("--log-level", choices=LOG_LEVELS, help="debug, info (default), warning or error")
    # the same two flags after any subcommand (dshgs run ... -v); SUPPRESS keeps the top-level value
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="debug logging")
    common.add_argument("--log-level", choices=LOG_LEVELS, default=argparse.SUPPRESS,
                        help="debug, info (default), warning or error")
    sub = ap.add_subparsers(dest="cmd", metavar="COMMAND")

    def add(name: str, **kw) -> argparse.ArgumentParser:
        return sub.add_parser(name, parents=[common], **kw)

    def store_args(p):
        p.add_argument("--config", default=None, help="pipeline.yaml (default: ./pipeline.yaml)")
        p.add_argument("--artifacts", default=None, help="artifact store folder (default: ./artifacts)")

    r = add("run", help="run the pipeline on a source (cached per stage)",
                       description="Run every stage on SOURCE: a dataset name from pipeline.yaml, a video "
                                   "file, a folder of frames, or a scene/DAVIS/Waymo folder.")
    r.add_argument("source", metavar="SOURCE")
    r.add_argument("--name", help="name in the store (default: the dataset name or the folder's name)")
    store_args(r)
    r.add_argument("--profile", default=None, help="cpu (small, fast; default) or paper (the paper's settings)")
    r.add_argument("--set", dest="sets", action="append", default=[], metavar="STAGE.KEY=VALUE",
                   help="override a param, e.g. --set static.iterations=500 or --set source.max_side=480")
    r.add_argument("--until", metavar="STAGE", help="run up to and including STAGE (05_static or static)")
    r.add_argument("--only", metavar="STAGE", help="run only STAGE (its inputs must be cached)")
    r.add_argument("--force", nargs="?", const="all", action="append", metavar="STAGE",
                   help="recompute STAGE (or everything, without a value) even if cached")
    r.add_argument("--dry-run", action="store_true", help="print per stage whether and why it would run")
    r.add_argument("--device", default="auto", help="auto (cuda when available), cpu or cuda")
    r.add_argument("--no-progress", action="store_true", help="no progress bars")

    s = add("status", help="one row per stage: key, cached or why not, time, outputs")
    s.add_argument("source", metavar="SOURCE|NAME")
    s.add_argument("--name")
    s.add_argument("--profile", default=None)
    s.add_argument("--set", dest="sets", action="append", default=None, metavar="STAGE.KEY=VALUE")
    store_args(s)

    e = add("export", help="write the results in the documented export layout")
    e.add_argument("source", metavar="SOURCE|NAME")
    e.add_argument("--out", required=True, help="output folder")
    e.add_argument("--sliced", action="store_true",
                   help="also write sliced/00000.ply ...: one standard 3DGS PLY per frame (static + dynamic at that time)")
    e.add_argument("--web", metavar="WEBDIR",
                   help="also write a self-contained 4D viewer folder (index.html) that opens from file://")
    e.add_argument("--format", default="ply", choices=["ply", "spz"],
                   help="spz: also write static.spz and sliced/00000.spz ... (SPZ splats)")
    store_args(e)

    rd = add("render", help="a novel-view video of a finished run (CPU rasterizer; gsplat on CUDA)",
                        description="Render the reconstruction of SOURCE|NAME along a camera path into an H.264 mp4.")
    rd.add_argument("source", metavar="SOURCE|NAME")
    rd.add_argument("--out", required=True, help="the .mp4 to write")
    rd.add_argument("--path", default="spiral", choices=["input", "orbit", "spiral", "interp"],
                    help="input: the input cameras; interp: smooth through them; spiral: around the mean "
                         "camera; orbit: a circle around the focus point (default spiral)")
    rd.add_argument("--time", default="all", help="all (the clip plays once) or an input frame index T (time stands still)")
    rd.add_argument("--layer", default="composite", choices=["composite", "static", "dynamic"])
    rd.add_argument("--size", help="WxH (default: the input frames' size)")
    rd.add_argument("--frames", type=int, help="number of video frames (default: the number of input frames)")
    rd.add_argument("--fps", type=float, help="frames per second (default: the source's, else 10)")
    store_args(rd)

    w = add("view", help="browse the reconstruction in 3D/4D: static + dynamic Gaussians at time t, input cameras",
            description="Serve a viewer (viser) of SOURCE|NAME: the static Gaussians, the dynamic ones sliced at the "
                        "time slider's frame (play), the input cameras as frustums, layer toggles. Works offline.")
    w.add_argument("source", metavar="SOURCE|NAME")
    w.add_argument("--port", type=int, default=7007)
    w.add_argument("--host", default="127.0.0.1", help="0.0.0.0 to let other machines connect")
    store_args(w)

    v = add("eval", help="metrics of an export folder against ground truth")
    v.add_argument("dir", help="an export folder (dshgs export ... --out DIR)")
    v.add_argument("--gt", required=True, help="ground-truth scene folder (scene layout or DAVIS-like)")
    v.add_argument("--json", help="also write the metrics to this JSON file")
    v.add_argument("--lpips", help="an LPIPS ONNX file (LPIPS is null without one)")

    b = add("submit", help="submit the pipeline of one or more sources to SLURM (or local subprocesses)",
                       description="One job per stage that is not cached, chained with afterok; resources per "
                                   "stage from pipeline.yaml `resources`, overridable here. Resubmitting skips "
                                   "what finished.")
    b.add_argument("sources", nargs="+", metavar="SOURCE")
    store_args(b)
    b.add_argument("--executor", choices=["slurm", "local"], required=True)
    b.add_argument("--profile", default=None)
    b.add_argument("--set", dest="sets", action="append", default=[], metavar="STAGE.KEY=VALUE")
    b.add_argument("--partition")
    b.add_argument("--account")
    b.add_argument("--gpus-per-job", type=int, help="GPUs for the stages that use one (default from pipeline.yaml)")
    b.add_argument("--cpus", type=int, help="CPUs per job (default per stage from pipeline.yaml)")
    b.add_argument("--mem-gb", type=int)
    b.add_argument("--timeout-min", type=int)
    b.add_argument("--device", default="auto")
    b.add_argument("--wait", action="store_true", help="wait until every job finished and report")

    y = add("synth", help="make a synthetic scene with exact ground truth")
    y.add_argument("scene", help="courtyard, still, tripod, parallel (a mover along the epipolar lines), "
                   "parallax (near static structure, sideways dolly), street (a wide lens driving down "
                   "a street), openair (the still scene under a clear sky) or rigidbox (a rigid "
                   "cart sliding and turning beside an articulated, deforming blob)")
    y.add_argument("--out", required=True)
    y.add_argument("--frames", type=int, default=40)
    y.add_argument("--size", default="256x144", help="WxH")
    y.add_argument("--seed", type=int, default=0)
    y.add_argument("--focal", type=float, default=None,
                   help="the lens as a multiple of the width (e.g. 0.6: a wide phone camera); default: the scene's")
    return ap


def _pipeline(args):
    from .pipeline import load_pipeline

    return load_pipeline(args.config or _repo_default(DEFAULT_CONFIG))


def _store(args):
    from .pipeline import Store

    return Store(args.artifacts or _repo_default(DEFAULT_ARTIFACTS))


def _status_rows(p, store) -> list[list[str]]:
    from .pipeline.runner import SOURCE_STAGE

    rows = []
    for st in p.steps:
        folder = SOURCE_STAGE if st.name == "source" else st.name
        man = store.manifest(p.dataset, folder, st.key) if st.cached else None
        state = "cached" if st.cached else st.reason
        if not st.cached and store.is_locked(p.dataset, folder, st.key):
            state = "running now (locked by another process)"
        got = None if st.cached else _preview(store, p.dataset, folder, st.key)
        if got:
            state += f"; preview {got[0].get('step')}/{got[0].get('planned_steps')}"
        secs = f"{man['wall_seconds']:.1f}s" if man else "-"
        outs = ", ".join(sorted({f.split('/')[0] for f in man.get("files", {})} - {"manifest.json", "log.txt"})[:6]) if man else ""
        rows.append([st.name, st.key, state, secs, outs])
    return rows


def _preview(store, dataset: str, folder: str, key: str):
    """(preview.json, its folder) of a training stage at work (train/preview.py), or None."""
    from .train.preview import PREVIEW_DIR, read_preview

    work = store.work_dir(dataset, folder, key)
    pre = read_preview(work)
    return (pre, work / PREVIEW_DIR) if pre else None


def _preview_lines(p, store) -> list[str]:
    """One line per stage at work with a preview: where it is and what it shows."""
    out = []
    for st in p.steps:
        got = None if st.cached else _preview(store, p.dataset, st.name, st.key)
        if got:
            pre, where = got
            psnr = pre.get("heldout_psnr") or pre.get("train_psnr")
            out.append(f"{st.name} preview (step {pre.get('step')} of {pre.get('planned_steps')}, "
                       f"{pre.get('seconds')} s, {pre.get('gaussians')} Gaussians"
                       + (f", {psnr:.2f} dB" if isinstance(psnr, (int, float)) else "") + f"): {where}")
    return out


def _table(rows, header) -> str:
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    widths[-1] = min(widths[-1], 60)
    line = lambda r: "  ".join(str(c)[:60].ljust(w) for c, w in zip(r, widths)).rstrip()
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def cmd_run(args) -> int:
    from .pipeline import execute, plan
    from .pipeline.runner import resolve_device

    pipe, store = _pipeline(args), _store(args)
    p, src = plan(pipe, args.source, store, name=args.name, profile=args.profile, sets=args.sets,
                  until=args.until, only=args.only, force=args.force)
    if args.dry_run:
        print(f"dataset {p.dataset} ({p.source_path}), profile {p.profile}")
        rows = [[s.name, s.key, ("would run: " + s.reason) if s.run else
                 ("cached" if s.cached else f"not selected ({s.reason})")] for s in p.steps]
        print(_table(rows, ["stage", "key", "plan"]))
        return 0
    todo = [s.name for s in p.steps if s.run]
    device = resolve_device(args.device) if todo else "cpu"  # no torch import when all is cached
    logging.getLogger("dshgs").info(
        f"dataset {p.dataset}: {len(todo)} of {len(p.steps)} steps to run ({', '.join(todo) or 'nothing'}), device {device}")
    t0 = time.time()
    execute(p, src, store, device=device, progress=not args.no_progress and sys.stderr.isatty())
    print(_table(_status_rows(p, store), ["stage", "key", "state", "time", "outputs"]))
    print(f"done in {time.time() - t0:.1f} s; artifacts in {store.root / p.dataset}")
    return 0


def _plan_for_name(args, pipe, store):
    """SOURCE or NAME: a name already in the store re-plans with the source and settings of its last run."""
    from .pipeline import plan

    latest = store.read_latest(args.source) if "/" not in args.source else None
    if latest and not Path(args.source).exists() and args.source not in pipe.datasets:
        return plan(pipe, latest["source"], store, name=args.source, profile=latest.get("profile"),
                    sets=latest.get("sets") or [])[0]
    return plan(pipe, args.source, store, name=getattr(args, "name", None),
                profile=getattr(args, "profile", None), sets=getattr(args, "sets", None) or [])[0]


def cmd_status(args) -> int:
    from .cluster.submit import job_state, read_jobs

    pipe, store = _pipeline(args), _store(args)
    p = _plan_for_name(args, pipe, store)
    print(f"dataset {p.dataset} ({p.source_path}), profile {p.profile}")
    rows = _status_rows(p, store)
    jobs = read_jobs(store, p.dataset)
    failures = []
    if jobs:
        for row in rows:
            rec = jobs.get(row[0])
            if rec and rec["key"] == row[1]:
                st = job_state(store, p.dataset, rec)
                row.insert(3, f"{rec['executor']} {rec['job_id']} {st['state']}")
                if st["state"] in ("FAILED", "DIED", "BLOCKED"):
                    failures.append((row[0], rec, st))
            else:
                row.insert(3, "-")
        print(_table(rows, ["stage", "key", "state", "job", "time", "outputs"]))
    else:
        print(_table(rows, ["stage", "key", "state", "time", "outputs"]))
    for line in _preview_lines(p, store):
        print(line)
    for stage, rec, st in failures:
        print(f"\n{stage}: job {rec['job_id']} {st['state']}; stderr tail:\n{st.get('stderr', '')}")
        print(f"resubmit: dshgs submit {p.source_path} --executor {rec['executor']} (finished stages are skipped)"
              f"\n  or run it here: {rec['resubmit']}")
    return 0


def cmd_export(args) -> int:
    from .export import export

    pipe, store = _pipeline(args), _store(args)
    p = _plan_for_name(args, pipe, store)
    out = export(p, store, Path(args.out), sliced=args.sliced, spz=args.format == "spz")
    print(f"exported {p.dataset} to {out}")
    if args.web:
        from .export.web import write_web

        w = write_web(out, Path(args.web))
        print(f"web viewer: {Path(args.web) / 'index.html'} ({w['bytes'] / 1e6:.2f} MB, "
              f"{w['static']} static + {w['dynamic']} dynamic Gaussians)")
    # what is not there, and why: a stage whose code changed since it ran is not exported
    # (its artifact is another key's), and the export then falls back (03's masks for 04's)
    from .export.locate import read_json_or_none

    def short(why: str, n: int) -> str:
        return why if len(why) <= n else why[:n - 3] + "..."

    summ = read_json_or_none(out / "summary.json") or {}
    missing, stand_ins = summ.get("missing") or {}, summ.get("stand_ins") or {}
    for item, why in missing.items():
        print(f"  not exported: {item}: {short(why, 160)}")
    for item, why in stand_ins.items():
        print(f"  {item} from {summ['exported'][item]}: {short(why, 140)}")
    stale = [i for i, w in {**missing, **stand_ins}.items() if "changed" in w]
    if stale:
        print(f"  to bring {', '.join(stale)} up to date: dshgs run {p.source_path} --name {p.dataset}")
    report = out / "report.html"
    if report.exists():
        print(f"report: {report.resolve()}")
    return 0


def cmd_view(args) -> int:
    from .novelview.hybrid_scene import load_hybrid
    from .viewer.server import Viewer

    pipe, store = _pipeline(args), _store(args)
    p = _plan_for_name(args, pipe, store)
    viewer = Viewer(load_hybrid(p, store), host=args.host, port=args.port)
    print(f"dshgs view: {p.dataset} at {viewer.url} (open it in a browser; Ctrl-C stops)", flush=True)
    try:
        viewer.serve_forever()
    except KeyboardInterrupt:
        return 0
    finally:
        viewer.stop()


def cmd_render(args) -> int:
    from .novelview.hybrid_scene import load_hybrid
    from .novelview.render_path import render_video

    pipe, store = _pipeline(args), _store(args)
    p = _plan_for_name(args, pipe, store)
    scene = load_hybrid(p, store)
    info = render_video(scene, Path(args.out), path=args.path, time=args.time, layer=args.layer,
                        size=args.size, frames=args.frames, fps=args.fps, progress=_progress())
    w, h = info["size"]
    print(f"wrote {info['out']} ({info['frames']} frames, {w}x{h}, {info['codec']}, {args.path} path, "
          f"{args.layer}; rendered in {info['render_seconds']:.1f} s)")
    return 0


def _progress():
    """A progress function (iterable, total, desc): bars on a terminal, log lines elsewhere."""
    from .progress import progress_for

    return progress_for(sys.stderr.isatty())


def cmd_eval(args) -> int:
    from .eval.score_export import eval_command

    eval_command(Path(args.dir), Path(args.gt), Path(args.json) if args.json else None,
                 lpips_onnx=Path(args.lpips) if args.lpips else None)
    return 0


def cmd_submit(args) -> int:
    from .cluster.submit import job_state, submit, wait_for

    config = args.config or _repo_default(DEFAULT_CONFIG)
    artifacts = args.artifacts or _repo_default(DEFAULT_ARTIFACTS)
    overrides = {"partition": args.partition, "account": args.account, "gpus": args.gpus_per_job,
                 "cpus": args.cpus, "mem_gb": args.mem_gb, "timeout_min": args.timeout_min}
    recs = submit(args.sources, executor=args.executor, config=config, artifacts=artifacts, profile=args.profile,
                  sets=args.sets, overrides=overrides, device=args.device, wait=args.wait)
    store = _store(args)
    rows, failed = [], 0
    for ds, jobs in recs.items():
        for r in jobs:
            st = job_state(store, ds, r)
            failed += st["state"] in ("FAILED", "DIED", "BLOCKED")
            rows.append([ds, r["stage"], r["job_id"], st["state"], r["key"]])
    print(_table(rows, ["dataset", "stage", "job", "state", "key"]) if rows else "everything is cached; nothing submitted")
    return 1 if failed and (args.wait or args.executor == "local") else 0


def cmd_synth(args) -> int:
    from .synth import generate

    try:
        w, h = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        raise DshgsError(f"--size {args.size!r}: expected WxH, e.g. 256x144") from None
    out = generate(args.scene, Path(args.out), frames=args.frames, size=(w, h), seed=args.seed,
                   focal=args.focal)
    print(f"wrote {args.scene} ({args.frames} frames, {w}x{h}) to {out}")
    return 0


COMMANDS = {"run": cmd_run, "status": cmd_status, "export": cmd_export, "eval": cmd_eval, "render": cmd_render, "view": cmd_view,
            "synth": cmd_synth, "submit": cmd_submit}


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    level = args.log_level or ("debug" if args.verbose else "info")
    logging.basicConfig(level=getattr(logging, level.upper()),
                        format="[dshgs] %(name)s: %(message)s", stream=sys.stderr)
    if args.cmd is None:
        ap.print_help()
        return 2
    try:
        return COMMANDS[args.cmd](args)
    except DshgsError as e:
        print(f"dshgs {args.cmd}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"dshgs {args.cmd}: interrupted; re-run the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
