"""The content-addressed artifact store.

    <root>/<dataset>/<NN_stage>/<key>/            a complete artifact (manifest.json inside)
    <root>/<dataset>/<NN_stage>/.work-<key>/      work in progress (renamed into place when done)
    <root>/<dataset>/<NN_stage>/.lock-<key>       flock: one process computes a key
    <root>/<dataset>/latest.json                  the keys of the last run (export/status use it)
    <root>/.digests.json                          sha256 cache by (path, size, mtime_ns)

An artifact is complete iff its folder exists under its key; it only ever appears there by
an atomic rename of a work folder whose manifest.json was written last. A crash therefore
leaves at most a `.work-*` folder (whose `.checkpoint/` a re-run resumes from).
"""
from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import re
import shutil
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from ..errors import DshgsError
from ..io import read_json_record

DATASET_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
MANIFEST = "manifest.json"
CHECKPOINT_DIR = ".checkpoint"


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def make_key(stage: str, code_hash: str, version: int, params: dict, input_keys: dict) -> str:
    """The cache key: code (folder hash + VERSION), resolved params, and the input keys."""
    payload = canonical_json({"stage": stage, "code": code_hash, "version": version,
                              "params": params, "inputs": input_keys})
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def check_dataset_name(name: str) -> str:
    if not DATASET_NAME.fullmatch(name) or ".." in name:
        raise DshgsError(f"dataset name {name!r} is not allowed: use letters, digits, '.', '_' and '-' "
                         f"(no '/' or '..'), e.g. --name my-scene")
    return name


class DigestCache:
    """sha256 of big files, computed once per (path, size, mtime_ns)."""

    def __init__(self, file: Path):
        self.file = file
        self._lock = threading.Lock()
        self._data = read_json_record(file) or {}
        self._dirty = False

    def digest(self, path: Path) -> str:
        path = Path(path).resolve()
        st = path.stat()
        ident = f"{st.st_size}:{st.st_mtime_ns}"
        with self._lock:
            hit = self._data.get(str(path))
            if isinstance(hit, list) and len(hit) == 2 and hit[0] == ident:
                return hit[1]
        d = sha256_file(path)
        with self._lock:
            self._data[str(path)] = [ident, d]
            self._dirty = True
        return d

    def save(self) -> None:
        if not self._dirty:
            return
        try:
            self.file.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.file.with_name(f".{self.file.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(self._data))
            os.replace(tmp, self.file)
            self._dirty = False
        except OSError:
            pass  # a cache: losing it only costs time


class Store:
    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.digests = DigestCache(self.root / ".digests.json")

    def stage_dir(self, dataset: str, stage: str) -> Path:
        return self.root / check_dataset_name(dataset) / stage

    def artifact(self, dataset: str, stage: str, key: str) -> Path:
        return self.stage_dir(dataset, stage) / key

    def work_dir(self, dataset: str, stage: str, key: str) -> Path:
        return self.stage_dir(dataset, stage) / f".work-{key}"

    def ensure_writable(self, dataset: str) -> None:
        d = self.root / check_dataset_name(dataset)
        try:
            d.mkdir(parents=True, exist_ok=True)
            probe = d / f".probe-{os.getpid()}"
            probe.write_text("")
            probe.unlink()
        except OSError as e:
            raise DshgsError(f"{d}: artifacts folder is not writable ({e.strerror}); "
                             f"fix its permissions or pass --artifacts DIR") from None

    # -- completeness and integrity ------------------------------------------------------
    def manifest(self, dataset: str, stage: str, key: str) -> dict | None:
        return read_json_record(self.artifact(dataset, stage, key) / MANIFEST)

    def verify(self, dataset: str, stage: str, key: str) -> list[str]:
        """Problems with a complete artifact (missing, resized or changed files), [] if sound."""
        folder = self.artifact(dataset, stage, key)
        man = self.manifest(dataset, stage, key)
        if man is None:
            return [f"{folder / MANIFEST} missing or unreadable"]
        files = man.get("files", {})
        if not isinstance(files, dict) or not all(isinstance(i, dict) and isinstance(i.get("size"), int)
                                                  and isinstance(i.get("sha256"), str) for i in files.values()):
            return [f"{folder / MANIFEST} has no valid file list"]
        problems = []
        for rel, info in files.items():
            p = folder / rel
            if not p.is_file():
                problems.append(f"{rel} missing")
            elif p.stat().st_size != info["size"]:
                problems.append(f"{rel} size changed")
            elif self.digests.digest(p) != info["sha256"]:
                problems.append(f"{rel} content changed (sha256 mismatch)")
        return problems

    def quarantine(self, dataset: str, stage: str, key: str) -> Path:
        """Move a damaged artifact aside so it is recomputed, keeping it for inspection."""
        src = self.artifact(dataset, stage, key)
        dst = src.with_name(f".corrupt-{key}-{time.time_ns()}-{os.getpid()}")  # unique even within a second
        os.replace(src, dst)
        return dst

    def latest_artifact(self, dataset: str, stage: str) -> dict | None:
        """Manifest of the most recently finished artifact of a stage (for 'why not cached')."""
        d = self.stage_dir(dataset, stage)
        best = None
        if d.is_dir():
            for sub in d.iterdir():
                man = None if sub.name.startswith(".") else read_json_record(sub / MANIFEST)
                if man is None or not isinstance(man.get("finished", 0), (int, float)):
                    continue
                if best is None or man.get("finished", 0) > best.get("finished", 0):
                    best = man
        return best

    # -- locking -------------------------------------------------------------------------
    @contextmanager
    def lock(self, dataset: str, stage: str, key: str, wait_log=None) -> Iterator[None]:
        """Exclusive per-key lock (flock). Blocks while another process computes the key."""
        d = self.stage_dir(dataset, stage)
        d.mkdir(parents=True, exist_ok=True)
        f = open(d / f".lock-{key}", "a+")
        try:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                if wait_log:
                    wait_log(f"{stage}: another process is computing {key}; waiting for it")
                fcntl.flock(f, fcntl.LOCK_EX)
            f.seek(0)
            f.truncate()
            f.write(f"{os.getpid()} {os.uname().nodename}\n")
            f.flush()
            yield
        finally:
            try:
                f.truncate(0)
            except OSError:
                pass
            fcntl.flock(f, fcntl.LOCK_UN)
            f.close()

    def is_locked(self, dataset: str, stage: str, key: str) -> bool:
        p = self.stage_dir(dataset, stage) / f".lock-{key}"
        if not p.exists():
            return False
        with open(p, "a+") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(f, fcntl.LOCK_UN)
        return False

    # -- work folders --------------------------------------------------------------------
    def prepare_work(self, dataset: str, stage: str, key: str) -> tuple[Path, bool]:
        """An empty work folder for `key`, keeping a checkpoint left by a crashed run.
        Returns (folder, resumed)."""
        work = self.work_dir(dataset, stage, key)
        resumed = (work / CHECKPOINT_DIR).is_dir() and any((work / CHECKPOINT_DIR).iterdir())
        if work.exists():
            for p in work.iterdir():
                if p.name == CHECKPOINT_DIR:
                    continue
                shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        work.mkdir(parents=True, exist_ok=True)
        return work, resumed

    def finalize(self, dataset: str, stage: str, key: str, work: Path, manifest: dict) -> Path:
        """Hash every file, write manifest.json last, rename the work folder into place."""
        shutil.rmtree(work / CHECKPOINT_DIR, ignore_errors=True)
        files = {}
        for p in sorted(work.rglob("*")):
            if p.is_file():
                rel = p.relative_to(work).as_posix()
                files[rel] = {"size": p.stat().st_size, "sha256": self.digests.digest(p)}
        manifest = dict(manifest, files=files, finished=time.time())
        write_json_atomic(work / MANIFEST, manifest)
        _fsync_dir(work)
        dst = self.artifact(dataset, stage, key)
        if dst.exists():  # --force: replace the old artifact
            old = dst.with_name(f".old-{key}-{os.getpid()}")
            os.replace(dst, old)
            os.replace(work, dst)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(work, dst)
        _fsync_dir(dst.parent)
        self.digests.save()
        return dst

    # -- run records ---------------------------------------------------------------------
    def write_latest(self, dataset: str, record: dict) -> None:
        write_json_atomic(self.root / dataset / "latest.json", record)

    def read_latest(self, dataset: str) -> dict | None:
        return read_json_record(self.root / check_dataset_name(dataset) / "latest.json")


class Checkpoint:
    """Checkpoints of a long stage, inside its work folder (so they survive a crash and die
    with the artifact's completion). `save` is atomic; `load` returns (state, step) or None."""

    def __init__(self, work: Path, every: int = 0, log=None):
        self.dir = work / CHECKPOINT_DIR
        self.every = every
        self.log = log

    def due(self, step: int) -> bool:
        return self.every > 0 and step > 0 and step % self.every == 0

    def save(self, state: dict, step: int) -> None:
        import torch

        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = self.dir / f".ckpt.{os.getpid()}.tmp"
        try:
            torch.save({"step": int(step), "state": state}, tmp)
        except RuntimeError as e:  # torch reports a full disk as "unexpected pos ..."
            full = _nearly_full(self.dir)
            tmp.unlink(missing_ok=True)
            if full:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp)) from e
            raise
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, self.dir / "ckpt.pt")

    def load(self) -> tuple[dict, int] | None:
        import torch

        f = self.dir / "ckpt.pt"
        if not f.is_file():
            return None
        try:
            blob = torch.load(f, map_location="cpu", weights_only=True)
        except Exception:  # a checkpoint torn by a crash: start over rather than fail
            if self.log:
                self.log.warning(f"{f}: unreadable checkpoint, starting from scratch")
            return None
        if not (isinstance(blob, dict) and "state" in blob and isinstance(blob.get("step"), int)):
            if self.log:
                self.log.warning(f"{f}: not a checkpoint of this stage, starting from scratch")
            return None
        return blob["state"], blob["step"]


def write_json_atomic(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2, default=str)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if e.errno == errno.ENOSPC:
            raise DshgsError(f"{path}: no space left on device; free space or pass --artifacts DIR") from None
        raise DshgsError(f"{path}: cannot be written ({e.strerror}); remove what is in the way or pass "
                         "--artifacts DIR") from None


def _nearly_full(path: Path, margin: int = 1 << 20) -> bool:
    """Less than `margin` bytes free for us on the file system of `path`."""
    try:
        st = os.statvfs(path)
    except OSError:
        return False
    return st.f_bavail * st.f_frsize < margin


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass
