"""Store a Source as the pipeline's "source" artifact.

  out_dir/frames/00000.png ...  RGB 8-bit, after range/stride/resize, renumbered from 0
  out_dir/camera.json           {"width", "height", "fps", "K" [3][3], "K_source":
                                 "source"|"guess", "world_to_camera": [T][4][4] | null,
                                 "distortion": [k1,k2,p1,p2,k3] | null,
                                 "frame_names": [T] names in the source's own numbering}
  out_dir/source.json           {"kind", "root", "options", "num_frames", "native_size",
                                 "skipped": [{"file", "reason"}] input entries left out}

camera.json carries only what the INPUT knows (Waymo ego poses, its K); ground truth
(scene cameras.json, masks) is never written here.
"""
from __future__ import annotations

from pathlib import Path

from ..errors import DshgsError
from ..io import write_image, write_json
from .base import Source, guess_K


def ingest(source: Source, out_dir: Path, progress: bool = True) -> dict:
    """Write the frames, camera.json and source.json of `source` into `out_dir`.

    Returns small counts for the artifact's manifest: kind, frames, width, height, K_source,
    and, when the source left input entries out, skipped (the first 50, "name: reason")
    and skipped_count.
    """
    from tqdm.auto import tqdm

    K, K_source = (source.K, "source") if source.K is not None else (
        guess_K(source.width, source.height), "guess")
    focal = source.options.focal
    if focal is not None:
        if source.K is not None:
            raise DshgsError(f"source.focal={focal}: {source.root} gives its own intrinsics (K); "
                             "drop source.focal (it is for sources without them)")
        K, K_source = guess_K(source.width, source.height, float(focal)), "source"
    out_dir = Path(out_dir)
    frames = out_dir / "frames"
    frames.mkdir(parents=True, exist_ok=True)
    for i in tqdm(range(source.num_frames), desc=f"ingest {source.kind}", disable=not progress,
                  dynamic_ncols=True, leave=False):
        write_image(frames / f"{i:05d}.png", source.read_frame(i))

    distortion = getattr(source, "distortion", None)
    write_json(out_dir / "camera.json", {
        "width": source.width,
        "height": source.height,
        "fps": source.fps,
        "K": K.tolist(),
        "K_source": K_source,
        "world_to_camera": (None if source.world_to_camera is None
                            else [m.tolist() for m in source.world_to_camera]),
        "distortion": None if distortion is None else [float(v) for v in distortion],
        "frame_names": list(source.frame_names),
    })
    write_json(out_dir / "source.json", {
        "kind": source.kind,
        "root": str(source.root.resolve()),
        "options": source.options.to_dict(),
        "num_frames": source.num_frames,
        "native_size": list(source.native_size),
        "skipped": list(source.skipped),
    })
    counts = {"kind": source.kind, "frames": source.num_frames, "width": source.width,
              "height": source.height, "K_source": K_source}
    if source.skipped:  # named in the manifest too (source.json has them all)
        counts["skipped"] = [f"{s['file']}: {s['reason']}" for s in source.skipped[:50]]
        counts["skipped_count"] = len(source.skipped)
    return counts
