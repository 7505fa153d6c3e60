"""`dshgs export`: the results of a run in the documented export layout
(README.md, "Export layout": the folders other tools and the evaluation read).

    export(plan, store, out) -> out      # writes the layout, summary.json, videos/, report.html

Each export item comes from one stage's artifact (ITEMS: the first candidate present wins);
an item whose stage has not run (or, for the foreground, found nothing dynamic) is simply
absent, and summary.json's "exported" / "missing" say which ("stand_ins": an item a later
candidate provided, and why the first did not). Then the items other tools
open are derived from them (`tools.py`): static.ply merged with 06's demoted Gaussians,
dynamic.npz in world units, colmap/sparse/0 + colmap/images (undistorted, PINHOLE) +
colmap/masks, transforms.json, and with `sliced=True` sliced/00000.ply per frame. Everything is written into a
temporary sibling folder and renamed onto `out` at the end, so `out` is either the old
export or the complete new one.
"""
from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

from .. import io
from ..errors import DshgsError
from ..pipeline.runner import Plan
from ..pipeline.store import Store, write_json_atomic
from .locate import ITEMS, artifact_of, not_run_reason, source_dir, step_of
from .summary import summary
from .tools import derive_tool_items
from .videos import write_novel_views, write_videos

log = logging.getLogger("dshgs.export")

__all__ = ["ITEMS", "export", "summary", "write_export_cameras", "write_videos"]


def export(p: Plan, store: Store, out: Path, report: bool = True, sliced: bool = False,
           novel_views: bool = True, spz: bool = False) -> Path:
    """Copy every available result of plan `p` into `out` (the export layout); return `out`.

    report: also write report.html (dshgs.export.report.write_report).
    sliced: also write sliced/00000.ply ..., one static + dynamic 3DGS PLY per frame.
    spz: also write static.spz and sliced/00000.spz ... (SPZ, `spz.py`).
    novel_views: also render the short novel-view clips of videos/ (dshgs.novelview).
    Raises DshgsError when no stage of the plan has run yet.
    """
    if not any(s.cached for s in p.steps if s.name != "source"):
        raise DshgsError(f"{p.dataset}: nothing has run yet; run `dshgs run {p.source_path} "
                         f"--name {p.dataset}` first")
    out = Path(out)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise DshgsError(f"--out {out}: exists and is not a folder; pass a folder path")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-export-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        exported, missing, stand_ins = _copy_items(p, store, tmp)
        derive_tool_items(p, store, tmp, exported, missing, sliced=sliced, spz=spz)
        videos = write_videos(tmp, source_dir(p, store), exported)
        if novel_views:
            videos.update(write_novel_views(p, store, tmp, missing))
        write_json_atomic(tmp / "summary.json", summary(p, store, exported, out_dir=tmp,
                                                        missing=missing, videos=videos, stand_ins=stand_ins))
        if report:
            from .report import write_report

            write_report(tmp, p, store)
        _replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _copy_items(p: Plan, store: Store, tmp: Path) -> tuple[dict, dict, dict]:
    """Copy ITEMS into `tmp`; returns (exported {item: "stage/rel"}, missing {item: why},
    stand_ins {item: why its preferred stage's copy is not the one exported})."""
    exported, missing, stand_ins = {}, {}, {}
    dyn = step_of(p, "06_dynamic")
    man = store.manifest(p.dataset, "06_dynamic", dyn.key) if dyn is not None and dyn.cached else None
    nothing_moves = man is not None and (man.get("result") or {}).get("dynamic_gaussians") == 0
    for item, candidates in ITEMS.items():
        if nothing_moves and item in ("foreground", "dynamic.npz"):  # the export layout: absent when nothing moves
            missing[item] = "nothing moves: 06_dynamic has no 4D Gaussians"
            continue
        why = []
        for stage, rel in candidates:
            art = artifact_of(p, store, stage)
            if art is None:
                why.append(not_run_reason(p, stage))
                continue
            src = art / rel
            if not src.exists():
                why.append(f"stage {stage} wrote no {rel}")
                continue
            if src.is_dir():
                shutil.copytree(src, tmp / item)
                _open_permissions(tmp / item)
            elif item == "cameras.json":
                write_export_cameras(src, tmp / item)
            else:
                shutil.copy2(src, tmp / item)
            exported[item] = f"{stage}/{rel}"
            if why:  # a later candidate stands in (03's masks for 04's final ones)
                stand_ins[item] = "; ".join(why)
            break
        else:
            missing[item] = "; ".join(why)
    return exported, missing, stand_ins


def write_export_cameras(src: Path, dest: Path) -> None:
    """04's cameras.json in the export layout: a frame SfM did not register has
    "world_to_camera": null (the layout's contract), also when 04 gave it an interpolated
    pose; that guess is kept beside it as "interpolated_world_to_camera", with "pose_source"
    saying how each pose was obtained (sfm, registered to the model afterwards, interpolated)."""
    d = io.read_json(src)
    for f in d.get("frames") or []:
        if isinstance(f, dict) and f.get("pose_source") == "interpolated":
            f["interpolated_world_to_camera"] = f.get("world_to_camera")
            f["world_to_camera"] = None
    io.write_json(dest, d)


def _open_permissions(folder: Path) -> None:
    """Folders made with mkdtemp are private (0700); an export is for reading: give every
    copied folder the usual umask permissions."""
    umask = os.umask(0)
    os.umask(umask)
    for d in [folder, *(p for p in folder.rglob("*") if p.is_dir())]:
        os.chmod(d, 0o777 & ~umask)


def _replace(tmp: Path, out: Path) -> None:
    """Put the finished `tmp` at `out`: the old export is moved aside first and deleted
    only after the rename, so an interruption never leaves `out` half-written."""
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old-export")
        shutil.rmtree(old, ignore_errors=True)
        out.rename(old)
    tmp.rename(out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
