"""Mutations for bench/fuzz.py: bytes, file-system entries, JSON/YAML trees and number text.

Every mutator is deterministic given its `rng` (numpy Generator), so a case is replayed
from (target, mutator, seed) alone. Byte mutators take and return `bytes`; file-system
mutators act on a path in place; tree mutators take and return a parsed JSON/YAML value.
"""
from __future__ import annotations

import json
import os
import shutil
import struct
from pathlib import Path

import numpy as np

# --------------------------------------------------------------------------- bytes


def _pos(rng, data: bytes, lo: int = 0) -> int:
    return int(rng.integers(lo, max(lo + 1, len(data))))


def truncate(data: bytes, rng) -> bytes:
    """Cut the file anywhere (the header, the middle, a few bytes off the end)."""
    where = rng.choice(["any", "head", "tail"])
    if where == "head":
        return data[: int(rng.integers(0, min(64, len(data)) + 1))]
    if where == "tail":
        return data[: max(0, len(data) - int(rng.integers(1, 65)))]
    return data[: _pos(rng, data)]


def bitflip(data: bytes, rng) -> bytes:
    b = bytearray(data)
    if not b:
        return bytes(b)
    for _ in range(int(rng.integers(1, 9))):
        i = _pos(rng, b)
        b[i] ^= 1 << int(rng.integers(0, 8))
    return bytes(b)


def bitflip_head(data: bytes, rng) -> bytes:
    """Flips in the first 128 bytes, where headers declare sizes and types."""
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 5))):
        if b:
            i = int(rng.integers(0, min(128, len(b))))
            b[i] ^= 1 << int(rng.integers(0, 8))
    return bytes(b)


def overwrite(data: bytes, rng) -> bytes:
    b = bytearray(data)
    if not b:
        return bytes(b)
    i = _pos(rng, b)
    n = int(rng.integers(1, 33))
    fill = rng.choice(["random", "zero", "ff"])
    run = (rng.integers(0, 256, n, dtype=np.uint8).tobytes() if fill == "random"
           else (b"\0" if fill == "zero" else b"\xff") * n)
    b[i:i + n] = run[: len(b) - i]
    return bytes(b)


def insert(data: bytes, rng) -> bytes:
    i = _pos(rng, data)
    return data[:i] + rng.integers(0, 256, int(rng.integers(1, 65)), dtype=np.uint8).tobytes() + data[i:]


def duplicate(data: bytes, rng) -> bytes:
    i = _pos(rng, data)
    j = min(len(data), i + int(rng.integers(1, 256)))
    return data[:j] + data[i:j] + data[j:]


def append_junk(data: bytes, rng) -> bytes:
    return data + rng.integers(0, 256, int(rng.integers(1, 5000)), dtype=np.uint8).tobytes()


def empty(data: bytes, rng) -> bytes:
    return b""


def garbage(data: bytes, rng) -> bytes:
    return rng.integers(0, 256, max(1, len(data)), dtype=np.uint8).tobytes()


_TEXTS = [b"hello\n", b"<html><body>404</body></html>\n", b"\xef\xbb\xbf{}\n",
          "d\u00e9j\u00e0 vu \u2603\n".encode(), b"\x00" * 100, b"NaN\n", b"[]\n"]


def text_garbage(data: bytes, rng) -> bytes:
    """Plausible but wrong text: what a user saves by mistake under the right name."""
    return _TEXTS[int(rng.integers(0, len(_TEXTS)))]


BYTE_MUTATORS = {f.__name__: f for f in (truncate, bitflip, bitflip_head, overwrite, insert, duplicate,
                                         append_junk, empty, garbage, text_garbage)}


# --------------------------------------------------------------------------- file-system entries


def fs_directory(path: Path, rng) -> str:
    """The file is a folder of the same name."""
    path.unlink()
    path.mkdir()
    return "a folder in place of the file"


def fs_dangling(path: Path, rng) -> str:
    path.unlink()
    path.symlink_to(path.parent / "no-such-target")
    return "a dangling symlink"


def fs_fifo(path: Path, rng) -> str:
    """A named pipe: opening it for reading would block forever."""
    path.unlink()
    os.mkfifo(path)
    return "a FIFO"


def fs_devzero(path: Path, rng) -> str:
    """A symlink to /dev/zero: endless bytes."""
    path.unlink()
    path.symlink_to("/dev/zero")
    return "a symlink to /dev/zero"


def fs_symlink_valid(path: Path, rng) -> str:
    """A symlink to a copy of the same file elsewhere: must read exactly like the file."""
    hidden = path.parent.parent / f".fuzz-link-target-{path.name}"
    shutil.move(path, hidden)
    path.symlink_to(hidden)
    return "a valid symlink"


FS_MUTATORS = {f.__name__: f for f in (fs_directory, fs_dangling, fs_fifo, fs_devzero, fs_symlink_valid)}

ODD_STEMS = ["with space", "ünïcödé-名前", "-leading-dash", "semi;colon", "new\nline", "x" * 200,
             "quote'\"", "dollar$HOME", "back\\slash", "tab\tname", "#hash", "%41percent"]


def odd_name(rng) -> str:
    return ODD_STEMS[int(rng.integers(0, len(ODD_STEMS)))]


# --------------------------------------------------------------------------- JSON / YAML trees

EVIL_VALUES = [None, "", "x", -1, 0, 1, 2 ** 64, 10 ** 30, -(10 ** 30), 1e308, float("nan"), float("inf"),
               float("-inf"), True, False, [], {}, [1, 2], [[1, 2], [3]], {"a": 1}, "1e999", "NaN",
               [[float("nan")] * 4] * 4, [[0.0] * 4] * 4, [[1e308] * 3] * 3, -0.5, 0.5, "../../etc"]


def _paths(tree, prefix=()):
    """Every (path, value) inside a JSON tree, the root included."""
    yield prefix, tree
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree[:8]):  # the first few items are enough
            yield from _paths(v, prefix + (i,))


def _set(tree, path, value):
    if not path:
        return value
    node = tree
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return tree


def _delete(tree, path):
    node = tree
    for p in path[:-1]:
        node = node[p]
    del node[path[-1]]
    return tree


def mutate_tree(tree, rng, extra_values=()):
    """One random edit: a value replaced by an evil one, a key deleted or added, a list
    shortened or lengthened. Returns (new tree, description)."""
    tree = json.loads(json.dumps(tree))  # a deep copy of plain types
    paths = list(_paths(tree))
    path, value = paths[int(rng.integers(0, len(paths)))]
    op = rng.choice(["replace", "replace", "replace", "delete", "add", "resize"])
    values = EVIL_VALUES + list(extra_values)
    if op == "delete" and path:
        return _delete(tree, path), f"delete {list(path)}"
    if op == "add" and isinstance(value, dict):
        value["fuzz_unknown_key"] = values[int(rng.integers(0, len(values)))]
        return tree, f"add a key under {list(path)}"
    if op == "resize" and isinstance(value, list):
        if value and rng.random() < 0.5:
            new = value[: int(rng.integers(0, len(value)))]
        else:
            new = value + value[:1] * int(rng.integers(1, 4)) if value else [0]
        return _set(tree, path, new), f"resize {list(path)} to {len(new)}"
    new = values[int(rng.integers(0, len(values)))]
    return _set(tree, path, json.loads(json.dumps(new))), f"set {list(path)} = {new!r:.40}"


def dump_json(tree) -> bytes:
    """JSON as Python writes it with allow_nan (NaN/Infinity literals are what a careless
    writer produces)."""
    return json.dumps(tree, indent=1).encode()


# --------------------------------------------------------------------------- number text


def mutate_numbers(text: str, rng) -> tuple[str, str]:
    """A whitespace-separated list of numbers with one edit."""
    tokens = text.split()
    op = rng.choice(["word", "nan", "inf", "huge", "drop", "extra", "zeros", "comma", "hex", "empty"])
    i = int(rng.integers(0, len(tokens))) if tokens else 0
    if op == "word" and tokens:
        tokens[i] = "abc"
    elif op == "nan" and tokens:
        tokens[i] = "nan"
    elif op == "inf" and tokens:
        tokens[i] = "-inf"
    elif op == "huge" and tokens:
        tokens[i] = "1e999"
    elif op == "drop" and tokens:
        del tokens[i]
    elif op == "extra":
        tokens.insert(i, "1.0")
    elif op == "zeros":
        tokens = ["0"] * len(tokens)
    elif op == "comma" and tokens:
        return ",".join(tokens) + "\n", op
    elif op == "hex" and tokens:
        tokens[i] = "0x10"
    elif op == "empty":
        return "", op
    return "\n".join(tokens) + "\n", op


# --------------------------------------------------------------------------- header fields

def png_huge(data: bytes, rng) -> bytes:
    """Declare a huge (or zero) width/height in the PNG IHDR, keeping its CRC valid so only
    the size is wrong."""
    import zlib

    if len(data) < 33 or data[12:16] != b"IHDR":
        return data
    w, h = [(100_000, 100_000), (2 ** 31 - 1, 1), (1, 2 ** 31 - 1), (0, 24), (65_535, 65_535),
            (30_000, 30_000)][int(rng.integers(0, 6))]
    ihdr = b"IHDR" + struct.pack(">II", w, h) + data[24:29]
    return data[:12] + ihdr + struct.pack(">I", zlib.crc32(ihdr) & 0xFFFFFFFF) + data[33:]


def jpeg_huge(data: bytes, rng) -> bytes:
    """Declare a huge (or zero) size in every JPEG SOF marker."""
    h, w = [(65_535, 65_535), (0, 32), (60_000, 60_000), (1, 65_535)][int(rng.integers(0, 4))]
    b = bytearray(data)
    i = 2
    while i + 9 < len(b):
        if b[i] == 0xFF and b[i + 1] in (0xC0, 0xC1, 0xC2):
            b[i + 5:i + 9] = struct.pack(">HH", h, w)
        i += 1
    return bytes(b)
