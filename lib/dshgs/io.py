"""Artifact I/O: atomic writes and readers that fail with a `DshgsError` naming the file.

Formats and conventions:
  images   PNG/JPEG via OpenCV; in memory uint8 [H,W,3] RGB (or float [0,1] on write).
  masks    bool [H,W] in memory; single-channel PNG with values 0/255 on disk.
  EXR      one [H,W] array per channel: uint32 -> UINT (instance ids), float16 -> HALF,
           float32 -> FLOAT (masks, alpha, depth); read back with the same dtypes.
  NPZ      np.savez_compressed, no pickles.
  JSON     UTF-8, indent=2; numpy scalars/arrays and Paths are converted on write.
  COLMAP   sparse model folders (cameras/images/points3D .bin or .txt) via pycolmap.

Every writer goes through `atomic_write`, so a crash never leaves a half-written file
under the final name.
"""
from __future__ import annotations

import errno
import json
import os
import secrets
import shutil
import zipfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Mapping

import cv2
import numpy as np

from .errors import DshgsError

PathLike = str | os.PathLike


# --------------------------------------------------------------------------- atomic


@contextmanager
def atomic_write(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success fsync it and rename it to `path`.

    The temporary name keeps `path`'s suffix (some writers pick the format by it).
    If the block raises, the temporary file is removed and `path` is left untouched.
    The parent folder is created if missing.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Not tempfile.mkstemp: its 0600 mode would survive the rename; O_EXCL with 0666
    # gives the mode the umask would give any other new file.
    while True:
        tmp = path.parent / f".{path.stem}.{secrets.token_hex(4)}.tmp{path.suffix}"
        try:
            os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
            break
        except FileExistsError:
            continue
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _fsync_dir(folder: Path) -> None:
    # Makes the rename itself durable; not every filesystem allows opening a folder.
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_bytes(path: PathLike, data: bytes) -> None:
    with atomic_write(path) as tmp:
        tmp.write_bytes(data)


def _read_bytes(path: PathLike, what: str) -> bytes:
    path = Path(path)
    if not path.is_file():
        raise DshgsError(f"{what} {path} does not exist; check the path")
    try:
        return path.read_bytes()
    except OSError as e:
        raise DshgsError(f"cannot read {what} {path}: {e.strerror}; check its permissions") from e


# --------------------------------------------------------------------------- images

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8"


_TAIL = 4096  # bytes at the end of a file that hold its end marker (with padding)


def _check_complete(data: bytes, path: Path) -> None:
    """Raise if a PNG lacks its IEND chunk or a JPEG its EOI marker (a truncated file).

    OpenCV may decode a truncated JPEG into a grey-padded image with only a warning,
    so the end markers are checked explicitly. FFD9 cannot occur inside JPEG entropy
    data (0xFF is byte-stuffed there), so finding it near the end is reliable; a little
    trailing padding after the marker is tolerated.
    """
    _check_ends(data[:8], data[-_TAIL:], path)


def _check_ends(head: bytes, tail: bytes, path: Path) -> None:
    if head.startswith(_PNG_MAGIC):
        if b"IEND" not in tail[-64:]:
            raise DshgsError(f"image {path} is truncated (PNG has no IEND chunk); "
                             "re-export or re-download it")
    elif head.startswith(_JPEG_MAGIC):
        if b"\xff\xd9" not in tail:
            raise DshgsError(f"image {path} is truncated (JPEG has no end-of-image marker); "
                             "re-export or re-download it")


def check_image_complete(path: PathLike) -> None:
    """Cheap check (reads 8 + 4096 bytes) that an image file exists, is not empty and is
    not truncated (PNG IEND / JPEG EOI present). Sources call it for every frame when they
    open, so a bad frame is refused before anything is written to the artifact store."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            size = f.seek(0, os.SEEK_END)
            f.seek(max(0, size - _TAIL))
            tail = f.read()
    except FileNotFoundError:
        raise DshgsError(f"image {path} does not exist; check the path") from None
    except OSError as e:
        raise DshgsError(f"cannot read image {path}: {e.strerror}; check its permissions") from None
    if not head:
        raise DshgsError(f"image {path} is empty (0 bytes); re-export or remove it")
    _check_ends(head, tail, path)


def _to_uint8(img: np.ndarray) -> np.ndarray:
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        # 65535 -> 255 exactly: x / 257 maps the 16-bit range onto the 8-bit one.
        return np.round(img.astype(np.float32) / 257.0).astype(np.uint8)
    if np.issubdtype(img.dtype, np.floating):
        return np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)
    raise TypeError(f"unsupported image dtype {img.dtype}")


def _decode(path: PathLike) -> np.ndarray:
    """Decode an image file as stored (any depth/channel count); errors name the file."""
    path = Path(path)
    data = _read_bytes(path, "image")
    if not data:
        raise DshgsError(f"image {path} is empty (0 bytes); re-export or remove it")
    _check_complete(data, path)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DshgsError(f"image {path} cannot be decoded (corrupt, truncated or not an "
                         "image); re-export it as PNG or JPEG")
    return img


def read_image(path: PathLike) -> np.ndarray:
    """Read an image as uint8 [H,W,3] RGB.

    Grayscale is repeated to 3 channels, an alpha channel is dropped, 16-bit is scaled
    to 8-bit (x/257, rounded). Unreadable or truncated files raise DshgsError.
    """
    try:
        img = _to_uint8(_decode(path))
    except TypeError as e:
        raise DshgsError(f"image {path}: {e}; save it as 8- or 16-bit PNG/JPEG") from e
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 1:
        return np.repeat(img, 3, axis=2)
    if img.shape[2] == 4:
        img = img[:, :, :3]
    return np.ascontiguousarray(img[:, :, ::-1])  # BGR -> RGB


def _encode(path: Path, bgr: np.ndarray) -> bytes:
    ext = path.suffix.lower()
    if ext not in (".png", ".jpg", ".jpeg"):
        raise DshgsError(f"cannot write {path}: unsupported extension {ext!r}; use .png or .jpg")
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if ext in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, bgr, params)
    if not ok:
        raise DshgsError(f"OpenCV could not encode {path}")
    return buf.tobytes()


def write_image(path: PathLike, img: np.ndarray) -> None:
    """Write RGB uint8 [H,W,3] (or float [H,W,3] in [0,1], or gray [H,W]) as PNG/JPEG,
    atomically (JPEG quality 95)."""
    path = Path(path)
    img = _to_uint8(np.asarray(img))
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[:, :, ::-1]
    elif img.ndim != 2:
        raise ValueError(f"write_image expects [H,W,3] or [H,W], got {img.shape}")
    _write_bytes(path, _encode(path, np.ascontiguousarray(img)))


def write_rgba(path: PathLike, rgba: np.ndarray) -> None:
    """Write RGBA uint8 (or float in [0,1]) [H,W,4] as a PNG with alpha, atomically."""
    path = Path(path)
    rgba = _to_uint8(np.asarray(rgba))
    if rgba.ndim != 3 or rgba.shape[2] != 4:
        raise ValueError(f"write_rgba expects [H,W,4], got {rgba.shape}")
    if path.suffix.lower() != ".png":
        raise DshgsError(f"cannot write {path}: RGBA needs a .png name (JPEG has no alpha)")
    bgra = np.ascontiguousarray(rgba[:, :, [2, 1, 0, 3]])
    _write_bytes(path, _encode(path, bgra))


def read_rgba(path: PathLike) -> np.ndarray:
    """Read a PNG as uint8 [H,W,4] RGBA (opaque alpha=255 when the file has none)."""
    img = _to_uint8(_decode(path))
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 3:
        img = np.concatenate([img, np.full(img.shape[:2] + (1,), 255, np.uint8)], axis=2)
    return np.ascontiguousarray(img[:, :, [2, 1, 0, 3]])


def read_mask(path: PathLike) -> np.ndarray:
    """Read a mask image as bool [H,W].

    Any channel counts (palette/colour masks); values >= 128 are set. A file whose
    values are only 0/1 (label masks) is read as value > 0.
    """
    img = _to_uint8(_decode(path))
    if img.ndim == 3:
        img = img.max(axis=2)
    if img.max(initial=0) <= 1:
        return img > 0
    return img >= 128


def write_mask(path: PathLike, mask: np.ndarray) -> None:
    """Write a bool [H,W] mask as a single-channel 0/255 PNG, atomically."""
    path = Path(path)
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"write_mask expects [H,W], got {mask.shape}")
    if path.suffix.lower() != ".png":
        raise DshgsError(f"cannot write mask {path}: masks are PNG (JPEG would blur 0/255)")
    _write_bytes(path, _encode(path, np.where(mask.astype(bool), 255, 0).astype(np.uint8)))


# --------------------------------------------------------------------------- EXR


def _exr():
    import OpenEXR  # imported lazily: only EXR users pay for it

    return OpenEXR


_EXR_DTYPES = (np.dtype(np.uint32), np.dtype(np.float16), np.dtype(np.float32))


def write_exr(path: PathLike, channels: Mapping[str, np.ndarray]) -> None:
    """Write named [H,W] channels to a ZIP-compressed scanline EXR, atomically.

    dtype per channel: uint32 -> UINT, float16 -> HALF, float32 -> FLOAT; all channels
    share one shape. Other dtypes are refused (convert explicitly, e.g. ids.astype(np.uint32)).
    """
    OpenEXR = _exr()
    path = Path(path)
    if not channels:
        raise ValueError("write_exr needs at least one channel")
    shape = None
    exr_channels = {}
    for name, arr in channels.items():
        arr = np.asarray(arr)
        if arr.dtype not in _EXR_DTYPES:
            raise ValueError(f"EXR channel {name!r} has dtype {arr.dtype}; "
                             "use uint32, float16 or float32")
        if arr.ndim != 2:
            raise ValueError(f"EXR channel {name!r} must be [H,W], got {arr.shape}")
        if shape is not None and arr.shape != shape:
            raise ValueError(f"EXR channel {name!r} is {arr.shape}, others are {shape}")
        shape = arr.shape
        exr_channels[name] = OpenEXR.Channel(np.ascontiguousarray(arr))
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_write(path) as tmp:
        try:
            OpenEXR.File(header, exr_channels).write(str(tmp))
        except RuntimeError as e:  # OpenEXR reports a full disk as a RuntimeError
            if "No space left on device" in str(e):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path)) from e
            raise


def read_exr(path: PathLike) -> dict[str, np.ndarray]:
    """Read every channel of an EXR as {name: [H,W] array} keeping its dtype
    (UINT -> uint32, HALF -> float16, FLOAT -> float32). Corrupt/truncated -> DshgsError."""
    OpenEXR = _exr()
    path = Path(path)
    if not path.is_file():
        raise DshgsError(f"EXR {path} does not exist; check the path")
    try:
        f = OpenEXR.File(str(path), separate_channels=True)
        out = {name: np.array(ch.pixels, copy=True) for name, ch in f.channels().items()}
    except Exception as e:  # OpenEXR raises RuntimeError/ValueError/IndexError variously
        raise DshgsError(f"EXR {path} is corrupt or truncated ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''}); re-create it") from e
    if not out:
        raise DshgsError(f"EXR {path} has no channels; re-create it")
    return out


def check_finite(arrays: np.ndarray | Mapping[str, np.ndarray], path: PathLike):
    """Raise DshgsError naming `path` (and the channel) if a float array holds NaN/Inf.

    Returns `arrays` unchanged so it can wrap a reader: check_finite(read_exr(p), p).
    """
    items = arrays.items() if isinstance(arrays, Mapping) else [(None, arrays)]
    for name, arr in items:
        arr = np.asarray(arr)
        if not np.issubdtype(arr.dtype, np.floating):
            continue
        bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
        if bad:
            where = f" channel {name!r}" if name is not None else ""
            raise DshgsError(f"{path}{where} holds {bad} NaN/Inf values; "
                             "re-create it from finite data")
    return arrays


# --------------------------------------------------------------------------- NPZ / JSON


def write_npz(path: PathLike, arrays: Mapping[str, np.ndarray]) -> None:
    """Write arrays with np.savez_compressed, atomically (no pickled objects)."""
    with atomic_write(path) as tmp:
        with open(tmp, "wb") as f:  # a file object stops numpy appending ".npz"
            np.savez_compressed(f, **{k: np.asarray(v) for k, v in arrays.items()})


def read_npz(path: PathLike) -> dict[str, np.ndarray]:
    """Read every array of an .npz into memory. Corrupt/truncated -> DshgsError."""
    path = Path(path)
    if not path.is_file():
        raise DshgsError(f"NPZ {path} does not exist; check the path")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
        raise DshgsError(f"NPZ {path} is corrupt or truncated ({type(e).__name__}: {e}); "
                         "re-create it") from e


def _json_default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def write_json(path: PathLike, obj: Any) -> None:
    """Write pretty JSON (indent=2, trailing newline), atomically."""
    text = json.dumps(obj, indent=2, default=_json_default, allow_nan=False) + "\n"
    _write_bytes(path, text.encode("utf-8"))


def read_json(path: PathLike) -> Any:
    """Read a JSON file; invalid JSON -> DshgsError with the line and column."""
    data = _read_bytes(path, "JSON")
    try:
        return json.loads(data.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise DshgsError(f"JSON {path} is not UTF-8 text; re-create it") from e
    except json.JSONDecodeError as e:
        raise DshgsError(f"JSON {path} is invalid at line {e.lineno} column {e.colno}: "
                         f"{e.msg}; fix or re-create it") from e


# --------------------------------------------------------------------------- COLMAP


def read_colmap(path: PathLike):
    """Read a COLMAP sparse model folder (cameras/images/points3D .bin or .txt) as a
    pycolmap.Reconstruction. Missing or corrupt model -> DshgsError."""
    import pycolmap

    path = Path(path)
    if not path.is_dir():
        raise DshgsError(f"COLMAP model folder {path} does not exist; check the path")
    if not any((path / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
        raise DshgsError(f"{path} is not a COLMAP model (no cameras.bin or cameras.txt); "
                         "point at the folder holding cameras/images/points3D")
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as e:  # pycolmap raises ValueError/IndexError/RuntimeError variously
        raise DshgsError(f"COLMAP model {path} is corrupt or incomplete "
                         f"({type(e).__name__}: {e}); re-create it") from e


def write_colmap(path: PathLike, reconstruction) -> None:
    """Write a pycolmap.Reconstruction as a binary model into folder `path`.

    Written into a sibling temporary folder first and renamed into place, so an
    interrupted write never leaves a partial model under `path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Not tempfile.mkdtemp: its 0700 mode would survive the rename (see atomic_write).
    while True:
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp"
        try:
            tmp.mkdir()
            break
        except FileExistsError:
            continue
    try:
        reconstruction.write(str(tmp))
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
