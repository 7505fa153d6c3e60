"""Artifact I/O: atomic writes and readers that fail with a `DshgsError` naming the file.

Formats and conventions:
  images   PNG/JPEG via OpenCV; EXR/TIFF frames read via OpenImageIO (EXR is scene-linear:
           encoded to sRGB); in memory uint8 [H,W,3] RGB (or float [0,1] on write).
  masks    bool [H,W] in memory; single-channel PNG with values 0/255 on disk.
  EXR      one [H,W] array per channel: uint32 -> UINT (instance ids), float16 -> HALF,
           float32 -> FLOAT (masks, alpha, depth); read back with the same dtypes.
  NPZ      np.savez_compressed, no pickles.
  JSON     UTF-8, indent=2; numpy scalars/arrays and Paths are converted on write.
  COLMAP   sparse model folders (cameras/images/points3D .bin or .txt) via pycolmap.

Every writer goes through `atomic_write`, so a crash never leaves a half-written file
under the final name.

Readers check what a file declares before allocating for it: an image or EXR over
`max_image_pixels()` (env DSHGS_MAX_IMAGE_PIXELS, default 2^28 = 268 MP; an 8K frame is
33 MP), an NPZ array larger than its stored bytes or over `max_array_bytes()` (env
DSHGS_MAX_ARRAY_BYTES, default 8 GiB), a COLMAP .bin whose counts overrun the file: each is
a one-line DshgsError naming the file, never a decoder's traceback or a huge allocation.
"""
from __future__ import annotations

import errno
import json
import os
import re
import secrets
import shutil
import struct
import zipfile
import zlib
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
    not truncated (PNG IEND / JPEG EOI present; an EXR/TIFF's last scanline decodes). Sources call it for every frame when they
    open, so a bad frame is refused before anything is written to the artifact store."""
    path = Path(path)
    if path.suffix.lower() in OIIO_EXTENSIONS and path.is_file() and path.stat().st_size:
        return oiio_check_complete(path)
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


def max_image_pixels() -> int:
    """The most pixels an image or EXR may declare (env DSHGS_MAX_IMAGE_PIXELS)."""
    return _env_int("DSHGS_MAX_IMAGE_PIXELS", 1 << 28)


def max_array_bytes() -> int:
    """The most bytes one NPZ array may declare (env DSHGS_MAX_ARRAY_BYTES)."""
    return _env_int("DSHGS_MAX_ARRAY_BYTES", 8 << 30)


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name, "")
    try:
        return int(value) if value.strip() else default
    except ValueError:
        raise DshgsError(f"environment variable {name}={value!r} must be an integer; fix or unset it") from None


_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def declared_image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) a PNG (IHDR) or JPEG (first SOF marker) header declares, read
    without decoding; None for other formats or a header too damaged to say."""
    if data.startswith(_PNG_MAGIC):
        if len(data) < 24 or data[12:16] != b"IHDR":
            return None
        w, h = struct.unpack(">II", data[16:24])
        return w, h
    if data.startswith(_JPEG_MAGIC):
        i = 2
        while i + 4 <= len(data):
            if data[i] != 0xFF:
                return None
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            if marker in _JPEG_SOF:
                if i + 9 > len(data):
                    return None
                h, w = struct.unpack(">HH", data[i + 5:i + 9])
                return w, h
            i += 2 + struct.unpack(">H", data[i + 2:i + 4])[0]
    return None


def check_declared_size(width: int, height: int, path: PathLike, what: str = "image") -> None:
    """Refuse a size that is empty or over max_image_pixels(), before anything is allocated."""
    if width <= 0 or height <= 0:
        raise DshgsError(f"{what} {path} declares an empty size {width}x{height}; the file is damaged, "
                         "re-export it")
    limit = max_image_pixels()
    if width * height > limit:
        raise DshgsError(f"{what} {path} declares {width}x{height} pixels ({width * height / 1e6:.0f} MP), "
                         f"over the {limit / 1e6:.0f} MP limit; downscale it, or raise DSHGS_MAX_IMAGE_PIXELS "
                         "if it is real")


def _decode(path: PathLike) -> np.ndarray:
    """Decode an image file as stored (any depth/channel count); errors name the file.
    The size the header declares is checked against the limit before decoding."""
    path = Path(path)
    data = _read_bytes(path, "image")
    if not data:
        raise DshgsError(f"image {path} is empty (0 bytes); re-export or remove it")
    _check_complete(data, path)
    size = declared_image_size(data)
    if size is not None:
        check_declared_size(*size, path)
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:  # OpenCV's own limits (CV_IO_MAX_IMAGE_PIXELS) and decoder asserts
        detail = (str(e).strip().splitlines() or [""])[-1][:120]
        raise DshgsError(f"image {path} cannot be decoded ({detail}); re-export it as PNG or JPEG") from None
    if img is None:
        raise DshgsError(f"image {path} cannot be decoded (corrupt, truncated or not an "
                         "image); re-export it as PNG or JPEG")
    return img


# Frame formats OpenCV's codecs do not cover well (float EXR, TIFF with its many layouts):
# read through OpenImageIO, the VFX industry's image library. PNG/JPEG stay on OpenCV.
OIIO_EXTENSIONS = (".exr", ".tif", ".tiff")


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """The sRGB transfer function (IEC 61966-2-1) on scene-linear values, clipped to [0, 1]."""
    x = np.clip(np.nan_to_num(x.astype(np.float32), nan=0.0), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


@contextmanager
def _oiio_open(path: Path):
    """An OpenImageIO ImageInput whose header was checked against the pixel limit (one open;
    a one-line DshgsError when it is not an image), closed after the block."""
    import OpenImageIO as oiio  # lazily: only EXR/TIFF frame users pay for it

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise DshgsError(f"image {path} cannot be opened ({_last_line(oiio.geterror(), 'not an image')}); "
                         "re-export it as EXR, TIFF or PNG")
    try:
        check_declared_size(inp.spec().width, inp.spec().height, path)
        yield inp
    finally:
        inp.close()


def _last_line(message: str, default: str) -> str:
    """The last line of an OpenImageIO error message (they span lines), or `default`."""
    lines = (message or "").strip().splitlines()
    return lines[-1][:120] if lines else default


def oiio_image_size(path: PathLike) -> tuple[int, int]:
    """(width, height) of an EXR/TIFF from its header (OpenImageIO), checked against the limit."""
    with _oiio_open(Path(path)) as inp:
        return inp.spec().width, inp.spec().height


def oiio_check_complete(path: PathLike) -> None:
    """Cheap check that an EXR/TIFF is not truncated: its last scanline (or tile) decodes.
    Sources call it for every frame when they open, like check_image_complete."""
    path = Path(path)
    with _oiio_open(path) as inp:
        s = inp.spec()
        if s.tile_width:
            x = s.x + (s.width - 1) // s.tile_width * s.tile_width
            y = s.y + (s.height - 1) // s.tile_height * s.tile_height
            last = inp.read_tile(x, y, s.z, "float")
        else:
            last = inp.read_scanline(s.y + s.height - 1, s.z, "float")
        err = inp.geterror()
    if last is None or err:
        raise DshgsError(f"image {path} is truncated or corrupt ({_last_line(err, 'no pixels')}); re-export it")


def _decode_oiio(path: Path) -> np.ndarray:
    """An EXR/TIFF frame as uint8 [H,W,C] RGB(A): float data (EXR, float TIFF) is taken as
    scene-linear and sRGB-encoded; integer data is scaled from its full range."""
    import OpenImageIO as oiio

    if not path.is_file():
        raise DshgsError(f"image {path} does not exist; check the path")
    with _oiio_open(path) as inp:  # an oversized or unreadable header is refused before decoding
        spec = inp.spec()
        floating = spec.format.basetype in (oiio.HALF, oiio.FLOAT, oiio.DOUBLE)
        pixels = inp.read_image(0, 0, 0, min(spec.nchannels, 4), "float" if floating else oiio.UNKNOWN)
        err = inp.geterror()
    if pixels is None or err:
        raise DshgsError(f"image {path} cannot be decoded ({_last_line(err or oiio.geterror(), 'no pixels')}); "
                         "the file is corrupt or truncated, re-export it")
    img = np.asarray(pixels)
    if img.ndim == 2:
        img = img[:, :, None]
    if floating:
        return np.round(linear_to_srgb(img) * 255.0).astype(np.uint8)
    return _to_uint8(img)


def read_image(path: PathLike) -> np.ndarray:
    """Read an image as uint8 [H,W,3] RGB.

    Grayscale is repeated to 3 channels, an alpha channel is dropped, 16-bit is scaled
    to 8-bit (x/257, rounded); EXR/TIFF come through OpenImageIO (float = scene-linear,
    sRGB-encoded). Unreadable or truncated files raise DshgsError.
    """
    if Path(path).suffix.lower() in OIIO_EXTENSIONS:
        img = _decode_oiio(Path(path))
        if img.shape[2] == 1:
            return np.repeat(img, 3, axis=2)
        return np.ascontiguousarray(img[:, :, :3])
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


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def natural_key(name: str) -> list:
    """Sort key so that 'f2.png' < 'f10.png' (digit runs compare as numbers)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def list_images(folder: PathLike | None) -> list[Path]:
    """PNG/JPEG files directly in `folder`, in natural name order ([] when it is absent).
    For an input folder, where every left-out entry must be named, see sources.base.scan_images."""
    if folder is None or not Path(folder).is_dir():
        return []
    files = [f for f in Path(folder).iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES]
    return sorted(files, key=lambda f: natural_key(f.name))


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
        window = OpenEXR.File(str(path), header_only=True).header()["dataWindow"]
        (x0, y0), (x1, y1) = (int(v) for v in window[0]), (int(v) for v in window[1])
    except Exception as e:  # noqa: BLE001 - OpenEXR raises RuntimeError/ValueError/KeyError variously
        raise DshgsError(f"EXR {path} is corrupt or truncated (its header cannot be read: "
                         f"{type(e).__name__}); re-create it") from None
    check_declared_size(x1 - x0 + 1, y1 - y0 + 1, path, what="EXR")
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
        _check_npz_sizes(path)
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except DshgsError:
        raise
    except (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError, KeyError, struct.error,
            NotImplementedError, MemoryError, TypeError) as e:
        raise DshgsError(f"NPZ {path} is corrupt or truncated ({type(e).__name__}: {e}); "
                         "re-create it") from e


def _check_npz_sizes(path: Path) -> None:
    """Each member's declared array must fit in the bytes it stores and under
    max_array_bytes(): numpy would allocate the declared size first."""
    limit = max_array_bytes()
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            if not info.filename.endswith(".npy"):
                continue
            with zf.open(info) as member:
                version = np.lib.format.read_magic(member)
                read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                        else np.lib.format.read_array_header_2_0)
                shape, _, dtype = read(member)
            if any(int(d) < 0 for d in shape):
                raise DshgsError(f"NPZ {path}: array {info.filename[:-4]!r} declares shape {shape}; re-create it")
            need = int(np.prod(shape, dtype=object)) * dtype.itemsize
            if need > info.file_size or need > limit:
                raise DshgsError(f"NPZ {path}: array {info.filename[:-4]!r} declares shape {shape} "
                                 f"({need} bytes) but stores {info.file_size} bytes (limit {limit}); "
                                 "the file is damaged, re-create it")


def _json_default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def json_safe(obj):
    """A copy of `obj` (dicts, lists, numbers) with every non-finite float (nan, inf: an
    undefined ratio, an unmeasured parallax) as None, written as JSON null; numpy scalars
    become Python numbers."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    return obj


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
    except RecursionError:
        raise DshgsError(f"JSON {path} is nested too deeply to be data; re-create it") from None


def read_json_record(path: PathLike, max_bytes: int = 64 << 20) -> dict | None:
    """A small JSON object the pipeline wrote itself (a manifest, latest.json), or None when
    it is missing, not a regular file (a FIFO would block, /dev/zero never ends), larger
    than `max_bytes`, not UTF-8 JSON, or not an object: the caller treats it as absent."""
    path = Path(path)
    try:
        if not path.is_file() or path.stat().st_size > max_bytes:
            return None
        obj = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, ValueError, RecursionError):  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        return None
    return obj if isinstance(obj, dict) else None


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
    check_colmap_files(path)
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as e:  # pycolmap raises ValueError/IndexError/RuntimeError variously
        raise DshgsError(f"COLMAP model {path} is corrupt or incomplete "
                         f"({type(e).__name__}: {e}); re-create it") from e


def colmap_points(rec) -> tuple[np.ndarray, np.ndarray]:
    """xyz [M,3] float64 (world units) and rgb [M,3] uint8 of a pycolmap.Reconstruction's
    finite 3D points, in point-id order (a fixed order: a Gaussian init must not depend on a
    dict's order)."""
    ids = sorted(rec.points3D.keys())
    if not ids:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    xyz = np.array([rec.points3D[i].xyz for i in ids], np.float64)
    rgb = np.array([rec.points3D[i].color for i in ids], np.uint8)
    keep = np.all(np.isfinite(xyz), axis=1)
    return xyz[keep], rgb[keep]


COLMAP_FILES = ("cameras", "images", "points3D", "rigs", "frames")


def check_colmap_files(folder: Path) -> None:
    """Walk a COLMAP model's files before pycolmap reads them: every one present is a
    regular file (a FIFO would block the reader), and in the .bin files every count and
    length fits in the bytes that follow (pycolmap trusts them: an empty or garbage file
    can make it loop or allocate for a very long time)."""
    for name in COLMAP_FILES:
        for ext in ("bin", "txt"):
            f = folder / f"{name}.{ext}"
            if (f.exists() or f.is_symlink()) and not f.is_file():
                raise DshgsError(f"COLMAP model file {f} is not a regular file; re-create the model")
    bins = {n: folder / f"{n}.bin" for n in COLMAP_FILES if (folder / f"{n}.bin").is_file()}
    for name, f in bins.items():
        data = _read_bytes(f, "COLMAP model file")
        try:
            _COLMAP_WALK[name](data)
        except (struct.error, IndexError, ValueError) as e:
            raise DshgsError(f"COLMAP model file {f} is corrupt or truncated ({e}); re-create the model "
                             "(re-run 04_sfm)") from None


class _Reader:
    """Little-endian fields of a COLMAP .bin, each read checked against the end."""

    def __init__(self, data: bytes):
        self.data, self.pos = data, 0

    def take(self, fmt: str):
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise ValueError(f"ends at byte {len(self.data)} inside a record")
        out = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return out

    def skip(self, count: int, size: int) -> None:
        if count < 0 or self.pos + count * size > len(self.data):
            raise ValueError(f"declares {count} entries of {size} bytes at byte {self.pos}, past its end "
                             f"({len(self.data)} bytes)")
        self.pos += count * size

    def count(self, min_record: int) -> int:
        n = self.take("Q")[0]
        self.skip(n, min_record)  # the cheapest record must fit: no loop over a huge count
        self.pos -= n * min_record
        return n


def _colmap_num_params(model_id: int) -> int:
    import pycolmap

    try:
        model = pycolmap.CameraModelId(model_id)
        create = getattr(pycolmap.Camera, "create_from_model_id", None) or pycolmap.Camera.create
        return len(create(1, model, 1.0, 1, 1).params)
    except Exception:  # noqa: BLE001 - pycolmap raises ValueError/TypeError for an unknown id
        raise ValueError(f"unknown camera model id {model_id}") from None


def _walk_cameras(data: bytes) -> None:
    r = _Reader(data)
    for _ in range(r.count(24)):
        _, model, _, _ = r.take("iiQQ")
        r.skip(_colmap_num_params(model), 8)


def _walk_images(data: bytes) -> None:
    r = _Reader(data)
    for _ in range(r.count(73)):
        r.take("I7dI")
        end = data.find(b"\0", r.pos)
        if end < 0:
            raise ValueError("an image name has no terminating NUL")
        r.pos = end + 1
        r.skip(r.take("Q")[0], 24)


def _walk_points(data: bytes) -> None:
    r = _Reader(data)
    for _ in range(r.count(51)):
        r.take("Q3d3Bd")
        r.skip(r.take("Q")[0], 8)


def _walk_rigs(data: bytes) -> None:
    r = _Reader(data)
    for _ in range(r.count(16)):
        _, sensors, _, _ = r.take("IIiI")
        for _ in range(max(0, sensors - 1)):
            if r.take("iIB")[2]:
                r.skip(7, 8)


def _walk_frames(data: bytes) -> None:
    r = _Reader(data)
    for _ in range(r.count(68)):
        r.take("II7d")
        r.skip(r.take("I")[0], 16)


_COLMAP_WALK = {"cameras": _walk_cameras, "images": _walk_images, "points3D": _walk_points,
                "rigs": _walk_rigs, "frames": _walk_frames}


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
